//! The CPU settings of `init_cpu_threads`, in a process of their own. mimalloc's purge
//! delay starts at its default (1000 ms in the bundled mimalloc v3, which also shows the option index is right:
//! its neighbours default to 1 and 0) and is -1 (freed pages kept) afterwards.

unimpa_msg::global_allocator!();

#[test]
fn init_sets_threads_once_and_keeps_freed_pages() {
    if ["MIMALLOC_PURGE_DELAY", "RAYON_NUM_THREADS", "CANDLE_NUM_THREADS"].iter().any(|k| std::env::var_os(k).is_some()) {
        return; // the user's settings win; nothing to check here
    }
    assert_eq!(unimpa_msg::allocator_purge_delay(), 1000, "mimalloc v3 default purge delay");
    unimpa_msg::init_cpu_threads();
    assert_eq!(unimpa_msg::allocator_purge_delay(), -1);
    assert_eq!(std::env::var("CANDLE_NUM_THREADS").as_deref(), Ok("1"));
    // One matmul thread, which candle reads from the environment (no core count per product).
    assert_eq!(std::env::var("RAYON_NUM_THREADS").as_deref(), Ok("1"));
    assert_eq!(candle_core::utils::get_num_threads(), 1);
    // Allocation still works after the change.
    let v: Vec<u64> = (0..1 << 20).collect();
    assert_eq!(v.iter().sum::<u64>(), (1u64 << 20) * ((1 << 20) - 1) / 2);
}
