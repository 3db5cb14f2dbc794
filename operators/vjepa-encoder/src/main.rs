//! dora entry point of the `vjepa-encoder` node.
unimpa_msg::global_allocator!();

fn main() -> anyhow::Result<()> {
    unimpa_msg::run::<vjepa_encoder::VJepaEncoderNode>()
}
