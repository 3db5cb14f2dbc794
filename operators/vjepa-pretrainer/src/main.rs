//! dora entry point of the `vjepa-pretrainer` node.
unimpa_msg::global_allocator!();

fn main() -> anyhow::Result<()> {
    unimpa_msg::init_cpu_threads();
    vjepa_pretrainer::node::main()
}
