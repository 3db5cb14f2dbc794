//! dora entry point of the `dataset-loader` node.
fn main() -> anyhow::Result<()> {
    unimpa_msg::run::<dataset_loader::DatasetLoader>()
}
