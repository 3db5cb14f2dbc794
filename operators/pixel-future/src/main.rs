//! dora entry point of the `pixel-future` operator.
unimpa_msg::global_allocator!();

fn main() -> anyhow::Result<()> {
    unimpa_msg::run::<pixel_future::PixelFutureNode>()
}
