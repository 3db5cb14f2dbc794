//! The allocator settings of `init_cpu_threads`, in a process of their own: mimalloc's purge
//! delay starts at its default (1000 ms in the bundled mimalloc v3, which also shows the option index is right:
//! its neighbours default to 1 and 0) and is -1 (freed pages kept) afterwards.

unimpa_msg::global_allocator!();

#[test]
fn init_keeps_freed_pages_unless_the_user_set_the_delay() {
    if std::env::var_os("MIMALLOC_PURGE_DELAY").is_some() {
        return; // the user's setting wins; nothing to check here
    }
    assert_eq!(unimpa_msg::allocator_purge_delay(), 1000, "mimalloc v3 default purge delay");
    unimpa_msg::init_cpu_threads();
    assert_eq!(unimpa_msg::allocator_purge_delay(), -1);
    assert_eq!(std::env::var("CANDLE_NUM_THREADS").as_deref(), Ok("1"));
    // Allocation still works after the change.
    let v: Vec<u64> = (0..1 << 20).collect();
    assert_eq!(v.iter().sum::<u64>(), (1u64 << 20) * ((1 << 20) - 1) / 2);
}
