//! dora entry point of the `dataset-loader` node.
unimpa_msg::global_allocator!();

fn main() -> anyhow::Result<()> {
    unimpa_msg::run::<dataset_loader::DatasetLoader>()
}
