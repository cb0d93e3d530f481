//! How an episode reads what it does not hold: the [`Source`] each kind of file implements.

use std::path::PathBuf;

use ndarray::{Array2, ArrayD};

use super::{
    BlockData, EpisodeError, Floats, Frame, Precomputed, Series, SpatialMap, StepAttn, StepBlock,
    StepLayers, StepTensors,
};

/// How an episode reads what it does not hold: implemented once per kind of source.
pub trait Source: Send + Sync + std::fmt::Debug {
    /// The attention of `step` and, when `target` is given, that target's gradient.
    fn read_step(&self, step: usize, target: Option<&str>) -> Result<StepTensors, EpisodeError>;
    /// Steps `steps` at once, with the gradient of each of `targets` (unknown targets are an
    /// error). The default reads them one by one.
    fn read_steps(
        &self,
        steps: std::ops::Range<usize>,
        targets: &[&str],
    ) -> Result<StepBlock, EpisodeError> {
        read_steps_each(self, steps, targets)
    }
    /// Step `step` read a run of layers at a time ([`super::Episode::step_layers`]); `None`
    /// where the source reads whole steps only (the default).
    fn step_layers(
        &self,
        step: usize,
        target: Option<&str>,
    ) -> Result<Option<StepLayers>, EpisodeError> {
        let _ = (step, target);
        Ok(None)
    }
    /// Lets go of what the source holds open (files, caches) until the next read.
    fn close(&self) {}
    /// One frame, flipped upright where the file stores it upside down.
    fn read_frame(&self, camera: &str, step: usize) -> Result<Frame, EpisodeError>;
    /// One whole series (small: [T, D]).
    fn read_series(&self, name: &str) -> Result<Series, EpisodeError>;
    /// A precomputed relevancy.
    fn read_precomputed(&self, name: &str) -> Result<Precomputed, EpisodeError>;
    /// A whole dataset of one of the additive groups a viewer reads as they are (`faithfulness/`,
    /// `steps/film/`), widened to f64. Sources without them have none.
    fn read_array(&self, path: &str) -> Result<ArrayD<f64>, EpisodeError> {
        Err(EpisodeError::Missing {
            path: PathBuf::new(),
            what: format!("dataset '{path}' (this kind of file has none)"),
        })
    }
    /// A dataset of `steps/reduced` (FORMAT.md), whole, in its own width, with its shape.
    /// Sources without reduced steps have none.
    fn read_reduced(&self, path: &str) -> Result<(Floats, Vec<usize>), EpisodeError> {
        Err(EpisodeError::Missing {
            path: PathBuf::new(),
            what: format!("dataset 'steps/reduced/{path}' (this kind of file has none)"),
        })
    }
    /// One step of a dataset of `steps/reduced`, as f64.
    fn read_reduced_step(&self, path: &str, step: usize) -> Result<ArrayD<f64>, EpisodeError> {
        let _ = step;
        Err(EpisodeError::Missing {
            path: PathBuf::new(),
            what: format!("dataset 'steps/reduced/{path}' (this kind of file has none)"),
        })
    }
    /// One step's image-space map (`steps/spatial/<method>/<target>/<camera>`), [h, w], upright
    /// as its frame is shown. Sources without such maps have none.
    fn read_spatial(&self, map: &SpatialMap, step: usize) -> Result<Array2<f64>, EpisodeError> {
        let _ = step;
        Err(EpisodeError::Missing {
            path: PathBuf::new(),
            what: format!(
                "image-space map '{}/{}/{}' (this kind of file has none)",
                map.method, map.target, map.camera
            ),
        })
    }
}

/// Steps `steps` read one by one through [`Source::read_step`], with each target's gradient
/// (the attention read once per step).
pub fn read_steps_each<S: Source + ?Sized>(
    src: &S,
    steps: std::ops::Range<usize>,
    targets: &[&str],
) -> Result<StepBlock, EpisodeError> {
    let mut attn = Vec::with_capacity(steps.len());
    let mut grads: Vec<Vec<StepAttn>> = vec![Vec::with_capacity(steps.len()); targets.len()];
    let mut n_tokens = Vec::with_capacity(steps.len());
    let mut present = Vec::with_capacity(steps.len());
    for s in steps.clone() {
        let mut names = targets.iter();
        let first = src.read_step(s, names.next().copied())?;
        n_tokens.push(first.n_tokens);
        present.push(first.present);
        attn.push(first.attn);
        let mut gs = first.grad.into_iter().chain(
            names
                .map(|name| Ok(src.read_step(s, Some(name))?.grad))
                .collect::<Result<Vec<_>, EpisodeError>>()?
                .into_iter()
                .flatten(),
        );
        for g in grads.iter_mut() {
            g.push(gs.next().expect("a gradient per target asked for"));
        }
    }
    Ok(StepBlock {
        start: steps.start,
        n_tokens,
        present,
        data: BlockData::Steps { attn, grads },
    })
}
