//! dora entry point of the `memory-trainer` node.
fn main() -> anyhow::Result<()> {
    memory_trainer::node::main()
}
