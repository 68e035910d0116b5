//! How the kernels share rayon's pool: small ops stay on the calling thread, large ones split
//! over the pool, and a forward runs on a pool thread itself ([`on_pool`]). Also the process
//! set-up the binaries do once at start-up (thread count, allocator).

use rayon::prelude::*;

/// Work (elements or multiply-adds) below which a kernel stays on the calling thread: handing
/// a job to rayon's pool costs a wake-up and a context switch each way, which is more than a
/// small op takes (the tiny model's forward spent ~30% in the scheduler when every kernel went
/// through the pool).
const PAR_MIN_WORK: usize = 1 << 18;

/// Whether `work` is worth rayon's pool.
pub(crate) fn threaded(work: usize) -> bool {
    work >= PAR_MIN_WORK && rayon::current_num_threads() > 1
}

/// Runs `f` on one of rayon's pool threads (at once when already on one, or when the pool has
/// one thread). A forward called from outside the pool hands each parallel op to the pool and
/// sleeps until it is done, so every op pays a wake-up of the caller, and with as many pool
/// threads as cores the woken caller competes with the still-spinning workers. Called from a
/// worker, the op's first half runs on the caller itself.
pub(crate) fn on_pool<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    if rayon::current_thread_index().is_some() || rayon::current_num_threads() <= 1 {
        f()
    } else {
        rayon::scope(|_| f())
    }
}

/// The threads that share a parallel op: rayon's pool size. (candle's `get_num_threads` reads
/// /proc/cpuinfo on every call unless RAYON_NUM_THREADS is set, ~30 us each, which the tiny
/// model's forward paid ~70 times.)
pub(crate) fn num_threads() -> usize {
    rayon::current_num_threads().max(1)
}

/// gemm's parallelism for a product of `madds` multiply-adds.
pub(crate) fn gemm_parallelism(madds: usize) -> gemm::Parallelism {
    if threaded(madds >> 4) {
        gemm::Parallelism::Rayon(num_threads())
    } else {
        gemm::Parallelism::None
    }
}

/// `f(index, chunk)` over the `chunk`-sized pieces of `data`, on rayon's pool only when `work`
/// is large enough.
pub(crate) fn chunks_for_each<T: Send>(
    data: &mut [T],
    chunk: usize,
    work: usize,
    f: impl Fn(usize, &mut [T]) + Sync + Send,
) {
    if threaded(work) {
        data.par_chunks_mut(chunk)
            .enumerate()
            .for_each(|(i, c)| f(i, c));
    } else {
        data.chunks_mut(chunk)
            .enumerate()
            .for_each(|(i, c)| f(i, c));
    }
}

/// `f(i)` for `i` in `0..count`, on rayon's pool only when `work` is large enough.
pub(crate) fn for_each_index(count: usize, work: usize, f: impl Fn(usize) + Sync + Send) {
    if threaded(work) {
        (0..count).into_par_iter().for_each(f);
    } else {
        (0..count).for_each(f);
    }
}

/// `(0..count).map(f).collect()`, on rayon's pool only when `work` is large enough.
pub(crate) fn map_collect<R: Send>(
    count: usize,
    work: usize,
    f: impl Fn(usize) -> R + Sync + Send,
) -> Vec<R> {
    if threaded(work) {
        (0..count).into_par_iter().map(f).collect()
    } else {
        (0..count).map(f).collect()
    }
}

/// Keeps large freed tensor buffers in the process heap instead of returning them to the
/// kernel. glibc serves allocations above its mmap threshold (at most 32 MB) with fresh
/// mappings, so every MLP activation or score block of VGGT-1B at 518² is page-faulted and
/// zeroed anew on every layer (~15% of a forward pass in kernel time). One arena: the forward
/// runs on a rayon thread, and glibc's per-thread arenas are 64 MiB heaps that are unmapped
/// whole when their last block is freed, so the 45 MB MLP activations of two frames were
/// mapped and faulted in again on every layer (`perf stat -e page-faults` of the 2-frame
/// VGGT-1B bench: 2.83 M faults, 1.84 M with one arena). No trimming at all (-1, mallopt(3)):
/// the DPT heads of two frames took 0.6 M of those faults, and with the 1 GiB trim threshold
/// part of what they freed went back to the kernel (1.56 M faults without trimming, the same
/// peak RSS). Binaries call this once at start-up;
/// it is a no-op on other C libraries.
pub fn tune_allocator() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only changes allocator parameters; called before threads allocate.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 1 << 30);
        libc::mallopt(libc::M_TRIM_THRESHOLD, -1);
        libc::mallopt(libc::M_ARENA_MAX, 1);
    }
}

/// Sets RAYON_NUM_THREADS to rayon's own default (the available parallelism) when it is not
/// set. candle 0.11 asks for its thread count on every matmul and, without that variable,
/// counts physical cores by reading /proc/cpuinfo each time (~30 us a call, ~17 calls per
/// tiny-model forward). rayon's pool size does not change. Binaries call this once at
/// start-up, before any other thread runs (setting a variable races with threads that read
/// the environment).
pub fn pin_thread_count() {
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        let n = std::thread::available_parallelism().map_or(1, |n| n.get());
        std::env::set_var("RAYON_NUM_THREADS", n.to_string());
    }
}

/// How long candle's elementwise pool (its "barrier pool", CPU ops on 64 Ki elements or more)
/// spins for the next op before it sleeps, in training, when `CANDLE_BARRIER_POOL_SPIN_LIMIT`
/// is not set. candle's default is 25,000 spins after every op; a training step alternates
/// candle's elementwise ops with rayon's convolutions and products, and on a 2-core machine the
/// spinning worker takes a core from rayon's workers. With 500, `benches/train_speed.sh` gave
/// 0.521 against 0.483 sequences/s and 30 against 36 CPU seconds (2-core AMD EPYC, 2 threads,
/// best of 2 alternating runs).
const TRAINING_SPIN_LIMIT: u32 = 500;

/// Sets `CANDLE_BARRIER_POOL_SPIN_LIMIT` for training (see [`TRAINING_SPIN_LIMIT`]) when it is
/// not set. Call before any other thread runs and before the first candle op (candle reads the
/// variable once, when its pool starts).
pub fn shorten_candle_spin_for_training() {
    if std::env::var_os("CANDLE_BARRIER_POOL_SPIN_LIMIT").is_none() {
        std::env::set_var(
            "CANDLE_BARRIER_POOL_SPIN_LIMIT",
            TRAINING_SPIN_LIMIT.to_string(),
        );
    }
}
