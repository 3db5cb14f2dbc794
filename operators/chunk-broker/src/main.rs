//! dora entry point of the `chunk-broker` operator.
unimpa_msg::global_allocator!();

fn main() -> anyhow::Result<()> {
    unimpa_msg::run::<chunk_broker::ChunkBroker>()
}
