//! dora entry point of the `memory-trainer` node.
unimpa_msg::global_allocator!();

fn main() -> anyhow::Result<()> {
    unimpa_msg::init_cpu_threads();
    memory_trainer::node::main()
}
