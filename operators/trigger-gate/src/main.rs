//! dora entry point of the `trigger-gate` operator.
fn main() -> anyhow::Result<()> {
    unimpa_msg::run::<trigger_gate::TriggerGate>()
}
