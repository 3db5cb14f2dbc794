//! dora entry point of the `vjepa-pretrainer` node.
fn main() -> anyhow::Result<()> {
    vjepa_pretrainer::node::main()
}
