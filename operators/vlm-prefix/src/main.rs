//! dora entry point of the `vlm-prefix` operator.
fn main() -> anyhow::Result<()> {
    unimpa_msg::run::<vlm_prefix::VlmPrefix>()
}
