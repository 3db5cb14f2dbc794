//! dora entry point of the `action-prior` operator.
unimpa_msg::global_allocator!();

fn main() -> anyhow::Result<()> {
    unimpa_msg::run::<action_prior::ActionPriorNode>()
}
