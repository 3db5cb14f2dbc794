//! dora entry point of the `observation-sync` operator.
unimpa_msg::global_allocator!();

fn main() -> anyhow::Result<()> {
    unimpa_msg::run::<observation_sync::ObservationSync>()
}
