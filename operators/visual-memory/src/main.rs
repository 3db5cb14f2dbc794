//! dora entry point of the `visual-memory` operator.
unimpa_msg::global_allocator!();

fn main() -> anyhow::Result<()> {
    unimpa_msg::run::<visual_memory::VisualMemoryNode>()
}
