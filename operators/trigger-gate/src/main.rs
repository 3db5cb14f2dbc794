//! dora entry point of the `trigger-gate` operator.
unimpa_msg::global_allocator!();

fn main() -> anyhow::Result<()> {
    unimpa_msg::run::<trigger_gate::TriggerGate>()
}
