//! dora entry point of the `memory-writer` operator.
unimpa_msg::global_allocator!();

fn main() -> anyhow::Result<()> {
    unimpa_msg::run::<memory_writer::MemoryWriterNode>()
}
