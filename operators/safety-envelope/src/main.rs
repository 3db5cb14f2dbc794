//! dora entry point of the `safety-envelope` operator.
fn main() -> anyhow::Result<()> {
    unimpa_msg::run::<safety_envelope::SafetyNode>()
}
