//! An episode's steps read in blocks and computed on worker threads: the way every
//! whole-episode computation (timelines, summaries, `relevancy` over many steps) reads.
//!
//! Each worker takes the next block of steps, reads it ([`Episode::read_steps`]: for HDF5 one
//! read of the chunks' stored bytes, decoded on that worker, outside the HDF5 library's lock),
//! computes every step of it and hands the results over; the block is dropped before the
//! next. Memory is a bounded window of steps per worker, whatever the episode's length.

use std::ops::Range;

use crate::episode::{Episode, Layout, StepBlock};

use super::AnalysisError;

/// The most bytes of step tensors one worker holds at once (as f64: a float32 file holds
/// half), unless one step alone is more.
pub const WINDOW_BYTES: usize = 2 << 20;

/// Steps of at least this many values (attention and gradients) are worked on one at a time,
/// each with every thread.
pub const BIG_STEP_VALUES: usize = 32 << 20;

/// One block: the steps read, and where the first one's result goes.
#[derive(Debug, Clone, PartialEq, Eq)]
struct Block {
    steps: Range<usize>,
    at: usize,
}

/// Values (attention and every gradient) of one step.
fn step_values(ep: &Episode, grads: usize) -> usize {
    let per = match ep.layout {
        Some(Layout::SelfAttn { layers, heads, n }) => layers * heads * n * n,
        Some(Layout::EncDec {
            enc_layers,
            dec_layers,
            heads,
            n,
            q,
        }) => heads * (enc_layers * n * n + dec_layers * (q * q + q * n)),
        None => 0,
    };
    per.saturating_mul(1 + grads)
}

/// `steps` cut into blocks: runs of consecutive steps, at most `window` long.
fn blocks(steps: &[usize], window: usize) -> Vec<Block> {
    let mut out: Vec<Block> = Vec::new();
    for (i, &s) in steps.iter().enumerate() {
        match out.last_mut() {
            Some(b) if b.steps.end == s && b.steps.len() < window => b.steps.end += 1,
            _ => out.push(Block {
                steps: s..s + 1,
                at: i,
            }),
        }
    }
    out
}

/// How many threads whole-episode work uses here: one inside a worker of a caller that keeps
/// the cores busy already (a summary over many episodes), [`crate::par::threads`] otherwise.
fn threads() -> usize {
    if crate::par::in_worker() {
        1
    } else {
        crate::par::threads()
    }
}

/// `f(block, i)` for every step of `steps` (the `i`-th of the block), read with the
/// gradients of `grads`, on worker threads; the results in the order of `steps`.
/// `progress(done, total)` is called for each step as its block finishes; returning false stops
/// early (`None`).
pub fn map_steps<R: Send>(
    ep: &Episode,
    grads: &[&str],
    steps: &[usize],
    f: impl Fn(&StepBlock, usize) -> R + Sync,
    mut progress: impl FnMut(usize, usize) -> bool,
) -> Result<Option<Vec<R>>, AnalysisError> {
    let values = step_values(ep, grads.len());
    // A step this big (π0's: 217 M values) is read and computed one at a time, on every core
    // (the reader decodes its chunks in parallel, the core fuses its maps in bands): two in
    // flight would hold twice its bytes.
    let threads = if values >= BIG_STEP_VALUES {
        1
    } else {
        threads()
    };
    let per_step = values.saturating_mul(8).max(1);
    let mut window = (WINDOW_BYTES / per_step).max(1);
    if threads > 1 {
        // Blocks enough for every worker to have several: an even finish.
        window = window.min(steps.len().div_ceil(4 * threads)).max(1);
    }
    let blocks = blocks(steps, window);
    let mut out: Vec<Option<R>> = (0..steps.len()).map(|_| None).collect();
    let mut failed: Option<(usize, AnalysisError)> = None;
    let mut done = 0;
    let total = steps.len();
    let complete = crate::par::run(
        blocks.len(),
        threads,
        |b| -> Result<Vec<R>, AnalysisError> {
            let block = ep.read_steps(blocks[b].steps.clone(), grads)?;
            Ok((0..block.len()).map(|i| f(&block, i)).collect())
        },
        |b, r| match r {
            Ok(rs) => {
                // One call per step, as a step-by-step loop would make them.
                let mut go = true;
                for (k, r) in rs.into_iter().enumerate() {
                    out[blocks[b].at + k] = Some(r);
                    done += 1;
                    go = go && progress(done, total);
                }
                go
            }
            Err(e) => {
                // The first failure seen stops the work and is the one reported.
                failed.get_or_insert((b, e));
                false
            }
        },
    );
    if let Some((_, e)) = failed {
        return Err(e);
    }
    if !complete {
        return Ok(None);
    }
    Ok(Some(
        out.into_iter()
            .map(|r| r.expect("every step computed"))
            .collect(),
    ))
}

/// [`map_steps`] for steps that are read a run of layers at a time (π0-size steps): one step
/// after another, `streamed(step)` gives its result, or `Ok(None)` where that path does not
/// apply, and then the step is read whole through `f` as [`map_steps`] reads it. `progress`
/// as [`map_steps`]'s.
pub fn map_steps_streamed<R: Send>(
    ep: &Episode,
    grads: &[&str],
    steps: &[usize],
    f: impl Fn(&StepBlock, usize) -> R + Sync,
    mut streamed: impl FnMut(usize) -> Result<Option<R>, AnalysisError>,
    mut progress: impl FnMut(usize, usize) -> bool,
) -> Result<Option<Vec<R>>, AnalysisError> {
    let mut out = Vec::with_capacity(steps.len());
    for (k, &s) in steps.iter().enumerate() {
        let r = match streamed(s)? {
            Some(r) => r,
            None => map_steps(ep, grads, &[s], &f, |_, _| true)?
                .and_then(|mut v| v.pop())
                .expect("one step, never stopped"),
        };
        out.push(r);
        if !progress(k + 1, steps.len()) {
            return Ok(None);
        }
    }
    Ok(Some(out))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn blocks_are_runs_of_consecutive_steps_cut_to_the_window() {
        let b = blocks(&[0, 1, 2, 3, 4, 7, 8, 3, 3], 3);
        let got: Vec<(Range<usize>, usize)> = b.into_iter().map(|b| (b.steps, b.at)).collect();
        assert_eq!(
            got,
            vec![(0..3, 0), (3..5, 3), (7..9, 5), (3..4, 7), (3..4, 8)]
        );
        assert!(blocks(&[], 4).is_empty());
    }
}
