//! dora entry point of the `world-expert` operator.
unimpa_msg::global_allocator!();

fn main() -> anyhow::Result<()> {
    unimpa_msg::run::<world_expert::WorldExpert>()
}
