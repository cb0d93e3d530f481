//! Work spread over threads, results in the order of the input.

/// How many threads parallel work uses: `ATTNSCOPE_THREADS`, else the machine's cores, 1 to 8.
/// Decided once per process.
pub fn threads() -> usize {
    static THREADS: std::sync::OnceLock<usize> = std::sync::OnceLock::new();
    *THREADS.get_or_init(threads_now)
}

fn threads_now() -> usize {
    std::env::var("ATTNSCOPE_THREADS")
        .ok()
        .and_then(|v| v.parse::<usize>().ok())
        .unwrap_or_else(|| {
            std::thread::available_parallelism()
                .map(|n| n.get())
                .unwrap_or(2)
        })
        .clamp(1, 8)
}

thread_local! {
    static WORKER: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Whether this thread is a worker of [`map`]: work inside it stays on one thread rather than
/// spreading over cores the map already keeps busy.
pub fn in_worker() -> bool {
    WORKER.with(|w| w.get())
}

/// How the relevancy core may run here: [`threads`] threads, or one inside a [`map`] worker
/// (the caller keeps the cores busy already); the CPU's best vector extension.
pub fn relevancy_exec() -> crate::relevancy::Exec {
    crate::relevancy::Exec {
        threads: if in_worker() { 1 } else { threads() },
        ..Default::default()
    }
}

/// `f` over `items` on up to `threads` threads (each taking the next item as it finishes one),
/// the results in the order of `items`. A panic in `f` propagates.
pub fn map<T: Sync, R: Send>(items: &[T], threads: usize, f: impl Fn(&T) -> R + Sync) -> Vec<R> {
    use std::sync::atomic::{AtomicUsize, Ordering};
    let threads = threads.clamp(1, items.len().max(1));
    if threads == 1 {
        return items.iter().map(f).collect();
    }
    let next = AtomicUsize::new(0);
    let mut done: Vec<(usize, R)> = std::thread::scope(|s| {
        let workers: Vec<_> = (0..threads)
            .map(|_| {
                s.spawn(|| {
                    WORKER.with(|w| w.set(true));
                    let mut mine = Vec::new();
                    loop {
                        let i = next.fetch_add(1, Ordering::Relaxed);
                        let Some(item) = items.get(i) else { break };
                        mine.push((i, f(item)));
                    }
                    mine
                })
            })
            .collect();
        workers
            .into_iter()
            .flat_map(|w| w.join().unwrap_or_else(|e| std::panic::resume_unwind(e)))
            .collect()
    });
    done.sort_by_key(|(i, _)| *i);
    done.into_iter().map(|(_, r)| r).collect()
}

#[cfg(test)]
mod tests {
    #[test]
    fn keeps_the_order_on_any_number_of_threads() {
        let items: Vec<u64> = (0..1000).collect();
        for t in [1, 2, 3, 8] {
            let out = super::map(&items, t, |x| x * x);
            assert_eq!(out, items.iter().map(|x| x * x).collect::<Vec<_>>());
        }
        assert!(super::map(&[] as &[u8], 4, |x| *x).is_empty());
    }
}
