//! dora entry point of the `flow-denoiser` operator.
unimpa_msg::global_allocator!();

fn main() -> anyhow::Result<()> {
    unimpa_msg::run::<flow_denoiser::FlowDenoiser>()
}
