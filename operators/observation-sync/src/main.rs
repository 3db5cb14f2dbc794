//! dora entry point of the `observation-sync` operator.
fn main() -> anyhow::Result<()> {
    unimpa_msg::run::<observation_sync::ObservationSync>()
}
