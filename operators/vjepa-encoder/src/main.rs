//! dora entry point of the `vjepa-encoder` node.
fn main() -> anyhow::Result<()> {
    unimpa_msg::run::<vjepa_encoder::VJepaEncoderNode>()
}
