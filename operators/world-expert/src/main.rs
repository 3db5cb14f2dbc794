//! dora entry point of the `world-expert` operator.
fn main() -> anyhow::Result<()> {
    unimpa_msg::run::<world_expert::WorldExpert>()
}
