//! dora entry point of the `iceoryx2-bridge` operator. `--layout` prints the
//! payload layouts (sizes, alignments, field offsets) as JSON, which the
//! Python mirror in `python/unimpa_iceoryx2.py` checks itself against.
unimpa_msg::global_allocator!();

fn main() -> anyhow::Result<()> {
    if std::env::args().any(|a| a == "--layout") {
        println!("{}", iceoryx2_bridge::layout_json());
        return Ok(());
    }
    unimpa_msg::run::<iceoryx2_bridge::Iceoryx2Bridge>()
}
