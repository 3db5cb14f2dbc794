//! dora entry point of the `memory-writer` operator.
fn main() -> anyhow::Result<()> {
    unimpa_msg::run::<memory_writer::MemoryWriterNode>()
}
