//! Typed, zero-copy messages for the unimpa dataflow.
//!
//! Every unimpa operator speaks these types: [`TensorMsg`] (an Arrow array +
//! `dtype`/`shape` metadata), [`ImageMsg`] (dora-hub image convention),
//! [`Bundle`] (several tensors in one buffer, e.g. per-layer K/V caches),
//! and UTF-8 text. [`NodeSchema`] describes an operator's ports with symbolic
//! dimensions; [`node::run`] is the one dora event loop that checks arrivals
//! against the schema, drops malformed messages with a precise error and
//! keeps going.

pub mod bundle;
pub mod dtype;
pub mod error;
pub mod image;
pub mod meta;
pub mod node;
pub mod schema;
pub mod tensor;

pub use bundle::{Bundle, BundleBuilder};
pub use dtype::DType;
pub use error::MsgError;
pub use image::{Encoding, ImageMsg};
pub use node::{run, Dispatcher, Input, Operator, Outputs, Payload};
pub use schema::{Bindings, Dim, NodeSchema, PortSpec};
pub use tensor::{Element, TensorMsg};

pub use dora_node_api::{MetadataParameters, Parameter};

#[doc(hidden)]
pub use mimalloc as __mimalloc;

/// CPU settings for every unimpa process, applied at start unless the user set them:
///
/// - `CANDLE_NUM_THREADS=1`. candle 0.11 runs large elementwise ops on a barrier pool whose
///   threads spin while they wait; on 2 cores shared with other processes (a dora graph has six
///   operators, training shares the machine with the sim) that spin was ~40% of a training step
///   (`perf`, docs/benchmarks.md, "CPU speed"), and one candle thread made the step ~1.45x faster.
/// - mimalloc's `purge_delay = -1` (`MIMALLOC_PURGE_DELAY`): by default mimalloc hands freed
///   pages back to the OS (v3: 1 s after they empty; arenas and segments on their own clocks), and candle frees and re-allocates every
///   activation each step, so the next step faults the pages in again and the kernel zeroes
///   them (`clear_page_erms` was a third of a training step under `perf`). Kept, the pages are
///   reused; the process keeps its peak memory instead.
/// - `RAYON_NUM_THREADS=1`: one thread for gemm's matrix products too. At this project's CPU
///   sizes (widths <= 256, <= 70 tokens) a product is too small to split: on the 2-core machine
///   the training step of UniMPA-small took 172 ms single-threaded vs 220 ms with gemm on both
///   cores, one inference plan 5.3 vs 8.3 ms (`unimpa bench train-step` / `infer`, docs/benchmarks.md,
///   "CPU speed"), and a dora graph's other processes get the second core. Set `RAYON_NUM_THREADS`
///   for large models (the paper presets) on a bigger machine. (Unset, candle 0.11 would also
///   recount the cores for every product by parsing `/proc/cpuinfo`.)
///
/// The Cargo profile this binary was built with, for benchmark tables: `dev` (what `cargo
/// build` makes and the graphs run: dependencies, the model and the dataset library at
/// opt-level 3 without debug assertions, our other crates at opt-level 1 with them) or
/// `release`.
pub fn build_profile() -> &'static str {
    if cfg!(debug_assertions) {
        "dev (deps + model opt-level 3, no debug assertions)"
    } else {
        "release"
    }
}

/// Call before any tensor work (first thing in `main`).
pub fn init_cpu_threads() {
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        // SAFETY (edition 2021: a safe call): at the start of main, before threads exist.
        std::env::set_var("CANDLE_NUM_THREADS", "1");
    }
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        // SAFETY: as above.
        std::env::set_var("RAYON_NUM_THREADS", "1");
    }
    if std::env::var_os("MIMALLOC_PURGE_DELAY").is_none() {
        allocator::keep_freed_pages();
    }
}

mod allocator {
    /// `mi_option_purge_delay` in mimalloc's `mi_option_e` (the same index in its v2 and v3 headers).
    const MI_OPTION_PURGE_DELAY: std::os::raw::c_int = 15;

    extern "C" {
        // mimalloc's C API (statically linked through the `mimalloc` crate).
        fn mi_option_set(option: std::os::raw::c_int, value: std::os::raw::c_long);
        fn mi_option_get(option: std::os::raw::c_int) -> std::os::raw::c_long;
    }

    /// Never purge freed pages (`purge_delay = -1`).
    pub fn keep_freed_pages() {
        // SAFETY: plain option setters of the linked allocator; any value is valid for this option.
        unsafe { mi_option_set(MI_OPTION_PURGE_DELAY, -1) }
    }

    /// The current purge delay in ms (-1: never).
    pub fn purge_delay() -> i64 {
        // SAFETY: a plain option getter.
        i64::from(unsafe { mi_option_get(MI_OPTION_PURGE_DELAY) })
    }
}

/// mimalloc's purge delay in ms (-1: freed pages are kept), as [`init_cpu_threads`] left it.
pub use allocator::purge_delay as allocator_purge_delay;

/// Makes mimalloc the global allocator of the binary that invokes it (one line at the top of
/// every unimpa `main.rs`). candle allocates a fresh buffer for nearly every tensor; with the
/// system allocator each large one is an `mmap` + page faults + `munmap`, which costs ~20% of a
/// training step on this machine (`../shared/notes/platform.md`). mimalloc keeps and reuses the
/// pages. Numerics are unchanged.
#[macro_export]
macro_rules! global_allocator {
    () => {
        #[global_allocator]
        static GLOBAL_ALLOCATOR: $crate::__mimalloc::MiMalloc = $crate::__mimalloc::MiMalloc;
    };
}
