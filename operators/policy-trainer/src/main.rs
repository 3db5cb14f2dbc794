//! dora entry point of the `policy-trainer` node (the training graph).
unimpa_msg::global_allocator!();

fn main() -> anyhow::Result<()> {
    unimpa_msg::run::<policy_trainer::node::TrainerNode>()
}
