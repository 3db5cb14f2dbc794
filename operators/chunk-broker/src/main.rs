//! dora entry point of the `chunk-broker` operator.
fn main() -> anyhow::Result<()> {
    unimpa_msg::run::<chunk_broker::ChunkBroker>()
}
