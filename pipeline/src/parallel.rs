//! Parallel reductions whose result does not depend on the number of threads.
//!
//! Floating-point addition is not associative, and rayon's `fold`/`reduce`/`sum` split work
//! where the thread pool and work stealing decide: the same data gives results that differ
//! in the last digits from run to run. [`ordered_fold`] cuts the items into fixed chunks,
//! folds each chunk in order (in parallel), then combines the chunk results in order, so a
//! report is byte for byte the same at 1 or 16 threads.

use rayon::prelude::*;

/// Items per chunk: large enough that the per-chunk overhead vanishes, small enough that a
/// 2-core machine has work to balance.
pub const CHUNK: usize = 4096;

/// `items.fold(init, fold)`, computed in parallel over fixed chunks of [`CHUNK`] items and
/// combined in chunk order with `combine`: deterministic for any number of threads.
pub fn ordered_fold<T, A, I, F, C>(items: &[T], init: I, fold: F, combine: C) -> A
where
    T: Sync,
    A: Send,
    I: Fn() -> A + Sync,
    F: Fn(A, &T) -> A + Sync,
    C: Fn(A, A) -> A,
{
    let partials: Vec<A> = items
        .par_chunks(CHUNK)
        .map(|chunk| chunk.iter().fold(init(), &fold))
        .collect();
    let mut partials = partials.into_iter();
    match partials.next() {
        Some(first) => partials.fold(first, combine),
        None => init(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_sum_is_the_same_at_any_thread_count() {
        // Values of very different size, so that the order of additions shows.
        let values: Vec<f64> = (0..100_000i32)
            .map(|i| ((i * 7919) % 1000) as f64 * 10f64.powi(i % 13 - 6))
            .collect();
        let sum_in = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| ordered_fold(&values, || 0.0, |s, v| s + v, |a, b| a + b))
        };
        let one = sum_in(1);
        for threads in [2, 3, 8] {
            assert_eq!(
                sum_in(threads).to_bits(),
                one.to_bits(),
                "{threads} threads"
            );
        }
        // The same as the chunked sum written out sequentially.
        let chunked = values
            .chunks(CHUNK)
            .map(|c| c.iter().fold(0.0, |s, v| s + v))
            .reduce(|a, b| a + b)
            .unwrap();
        assert_eq!(one.to_bits(), chunked.to_bits());
        assert_eq!(
            ordered_fold(&[] as &[f64], || 0.0, |s, v| s + v, |a, b| a + b),
            0.0
        );
    }
}
