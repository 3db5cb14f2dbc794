//! dora entry point of the `flow-denoiser` operator.
fn main() -> anyhow::Result<()> {
    unimpa_msg::run::<flow_denoiser::FlowDenoiser>()
}
