//! dora entry point of the `dataset-recorder` operator.
fn main() -> anyhow::Result<()> {
    unimpa_msg::run::<dataset_recorder::Recorder>()
}
