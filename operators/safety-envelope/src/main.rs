//! dora entry point of the `safety-envelope` operator.
unimpa_msg::global_allocator!();

fn main() -> anyhow::Result<()> {
    unimpa_msg::run::<safety_envelope::SafetyNode>()
}
