//! dora entry point of the `dataset-recorder` operator.
unimpa_msg::global_allocator!();

fn main() -> anyhow::Result<()> {
    unimpa_msg::run::<dataset_recorder::Recorder>()
}
