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

/// `work(i)` for every `i` in `0..n` on up to `threads` worker threads (each taking the next
/// `i` as it finishes one), every result handed to `done(i, r)` on the calling thread as it
/// arrives, in any order. `done` returning false stops the work: nothing more is started, and
/// `run` returns false once the workers have finished what they had. One thread: all on the
/// calling thread, in order. A panic in `work` propagates.
pub fn run<R: Send>(
    n: usize,
    threads: usize,
    work: impl Fn(usize) -> R + Sync,
    mut done: impl FnMut(usize, R) -> bool,
) -> bool {
    use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
    let threads = threads.clamp(1, n.max(1));
    if threads == 1 {
        for i in 0..n {
            if !done(i, work(i)) {
                return false;
            }
        }
        return true;
    }
    let next = AtomicUsize::new(0);
    let stop = AtomicBool::new(false);
    let (tx, rx) = std::sync::mpsc::channel::<(usize, R)>();
    std::thread::scope(|s| {
        let workers: Vec<_> = (0..threads)
            .map(|_| {
                let tx = tx.clone();
                let (next, stop, work) = (&next, &stop, &work);
                s.spawn(move || {
                    WORKER.with(|w| w.set(true));
                    loop {
                        if stop.load(Ordering::Relaxed) {
                            break;
                        }
                        let i = next.fetch_add(1, Ordering::Relaxed);
                        if i >= n {
                            break;
                        }
                        if tx.send((i, work(i))).is_err() {
                            break;
                        }
                    }
                })
            })
            .collect();
        drop(tx);
        let mut complete = true;
        for (i, r) in rx.iter() {
            if complete && !done(i, r) {
                complete = false;
                stop.store(true, Ordering::Relaxed);
            }
        }
        for w in workers {
            if let Err(e) = w.join() {
                std::panic::resume_unwind(e);
            }
        }
        complete
    })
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

    #[test]
    fn run_hands_every_result_over_once_and_stops_when_told() {
        for t in [1, 2, 5] {
            let mut seen = vec![0u32; 100];
            assert!(super::run(
                100,
                t,
                |i| i * 3,
                |i, r| {
                    assert_eq!(r, i * 3);
                    seen[i] += 1;
                    true
                }
            ));
            assert!(seen.iter().all(|&c| c == 1), "{t} threads");
            let mut got = 0;
            let done = super::run(
                100,
                t,
                |i| i,
                |_, _| {
                    got += 1;
                    got < 10
                },
            );
            assert!(!done);
            assert_eq!(got, 10, "{t} threads: nothing handed over once stopped");
        }
    }
}
