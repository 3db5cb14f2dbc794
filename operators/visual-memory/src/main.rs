//! dora entry point of the `visual-memory` operator.
fn main() -> anyhow::Result<()> {
    unimpa_msg::run::<visual_memory::VisualMemoryNode>()
}
