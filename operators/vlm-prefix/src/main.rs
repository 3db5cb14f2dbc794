//! dora entry point of the `vlm-prefix` operator.
unimpa_msg::global_allocator!();

fn main() -> anyhow::Result<()> {
    unimpa_msg::run::<vlm_prefix::VlmPrefix>()
}
