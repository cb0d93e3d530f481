//! The source of an episode file (HDF5, or a pickle of the same tree): steps, blocks of steps,
//! frames, series, image-space and precomputed maps, read on demand.

use ndarray::{Array2, Array4, ArrayD, Axis, Ix4};
use std::sync::Arc;

use crate::episode::tree::{join, Node, RowReads, Sel, Tree};
use crate::episode::{
    read_steps_each, BlockData, Camera, EpisodeError, Floats, Frame, Layout, Origin, Precomputed,
    Series, SeriesInfo, Source, SpatialMap, StepAttn, StepBlock, StepLayers, StepTensors,
};

use super::frames::read_frame_upright;

/// What the source needs to read a step.
#[derive(Debug)]
pub struct FormatSource {
    pub(super) tree: Arc<dyn Tree>,
    pub(super) address: String,
    pub(super) layout: Layout,
    pub(super) n_tokens: Option<Vec<usize>>,
    pub(super) token_mask: Option<ndarray::Array2<bool>>,
    pub(super) targets: Vec<String>,
    pub(super) cameras: Vec<Camera>,
    pub(super) series: Vec<SeriesInfo>,
    pub(super) precomputed: Vec<String>,
    pub(super) spatial: Vec<SpatialMap>,
    /// The steps whose full tensors are kept (`steps/kept`: entry k of `steps/attn` is step
    /// `kept[k]`), where not every step's are.
    pub(super) kept: Option<Vec<usize>>,
    /// Whether the file keeps full tensors at all.
    pub(super) full: bool,
}

fn to4(tree: &dyn Tree, path: &str, a: ArrayD<f64>) -> Result<Array4<f64>, EpisodeError> {
    let shape = a.shape().to_vec();
    a.into_dimensionality::<Ix4>().map_err(|_| {
        EpisodeError::invalid(
            tree.file(),
            format!("one step of '{path}'"),
            "[L, H, *, *]",
            format!("shape {shape:?}"),
        )
    })
}

/// Cuts padding: rows and columns at or past `n` along the axes given.
fn cut(a: Array4<f64>, rows: Option<usize>, cols: Option<usize>) -> Array4<f64> {
    let r = rows.unwrap_or(a.shape()[2]).min(a.shape()[2]);
    let c = cols.unwrap_or(a.shape()[3]).min(a.shape()[3]);
    if r == a.shape()[2] && c == a.shape()[3] {
        return a;
    }
    a.slice(ndarray::s![.., .., ..r, ..c]).to_owned()
}

/// Reads a [T], [T, D] or [T, K, D] series as [T, D] or [T, K * D].
pub(crate) fn read_series_2d(
    tree: &dyn Tree,
    path: &str,
    info: &SeriesInfo,
) -> Result<Series, EpisodeError> {
    let a = tree.read_f64(path, Sel::All)?;
    let shape = a.shape().to_vec();
    let t = shape.first().copied().unwrap_or(0);
    let data: Array2<f64> = a
        .into_shape_with_order((t, info.rows * info.width))
        .map_err(|e| EpisodeError::invalid(tree.file(), path, "[T, D]", e.to_string()))?;
    Ok(Series {
        info: info.clone(),
        data,
    })
}

impl FormatSource {
    fn read_attn(&self, base: &str, step: usize) -> Result<StepAttn, EpisodeError> {
        let tree = self.tree.as_ref();
        let nt = self.n_tokens.as_ref().map(|v| v[step]);
        let entry = self.entries(step..step + 1)?.start;
        let read = |part: &str| -> Result<Array4<f64>, EpisodeError> {
            let p = join(base, part);
            to4(tree, &p, tree.read_f64(&p, Sel::Index(entry))?)
        };
        Ok(match self.layout {
            Layout::SelfAttn { .. } => StepAttn::SelfAttn(cut(read("self")?, nt, nt)),
            Layout::EncDec { .. } => StepAttn::EncDec {
                encoder: cut(read("encoder")?, nt, nt),
                decoder: read("decoder")?,
                cross: cut(read("cross")?, None, nt),
            },
        })
    }
}

impl FormatSource {
    /// The entries of the full tensors that hold `steps` (the steps themselves, unless the file
    /// keeps some steps' only: then consecutive kept steps, or an error).
    fn entries(
        &self,
        steps: std::ops::Range<usize>,
    ) -> Result<std::ops::Range<usize>, EpisodeError> {
        let not_kept = |step| EpisodeError::NotKept {
            address: self.address.clone(),
            step,
            kept: if self.full {
                "the file keeps them at the steps of 'steps/kept'".into()
            } else {
                "none: the file holds reduced rows only".into()
            },
        };
        if !self.full {
            return Err(not_kept(steps.start));
        }
        let Some(kept) = &self.kept else {
            return Ok(steps);
        };
        let mut first = None;
        for (i, s) in steps.clone().enumerate() {
            let k = kept.binary_search(&s).map_err(|_| not_kept(s))?;
            let k0 = *first.get_or_insert(k);
            if k != k0 + i {
                return Err(not_kept(s));
            }
        }
        let k0 = first.unwrap_or(0);
        Ok(k0..k0 + steps.len())
    }

    /// The tokens `step` has, where `token_mask` says some are absent.
    fn present(&self, step: usize) -> Option<Vec<usize>> {
        self.token_mask.as_ref().and_then(|m| {
            let row = m.row(step);
            let idx: Vec<usize> = (0..row.len()).filter(|&i| row[i]).collect();
            (idx.len() < row.len()).then_some(idx)
        })
    }

    fn check_target(&self, name: &str) -> Result<(), EpisodeError> {
        if self.targets.iter().any(|t| t == name) {
            return Ok(());
        }
        Err(EpisodeError::not_found(
            &self.address,
            "target",
            name,
            self.targets.clone(),
        ))
    }
}

impl Source for FormatSource {
    fn read_steps(
        &self,
        steps: std::ops::Range<usize>,
        targets: &[&str],
    ) -> Result<StepBlock, EpisodeError> {
        let Layout::SelfAttn { layers, heads, n } = self.layout else {
            return read_steps_each(self, steps, targets);
        };
        for t in targets {
            self.check_target(t)?;
        }
        let entries = if steps.is_empty() {
            0..0
        } else {
            self.entries(steps.clone())?
        };
        let tree = self.tree.as_ref();
        let shape = [layers, heads, n, n];
        let read = |p: &str| -> Result<Floats, EpisodeError> {
            let (data, got) = tree.read_floats(p, entries.clone())?;
            if !steps.is_empty() && got != shape {
                return Err(EpisodeError::invalid(
                    tree.file(),
                    format!("one step of '{p}'"),
                    format!("{shape:?}"),
                    format!("shape {got:?}"),
                ));
            }
            Ok(data)
        };
        let attn = read("steps/attn/self")?;
        let mut grads = targets
            .iter()
            .map(|t| read(&join(&join("steps/grad", t), "self")))
            .collect::<Result<Vec<_>, _>>()?;
        // One width for the step: the widest tensor's (a float64 gradient beside float16
        // attention widens the attention, exactly).
        let width = grads
            .iter()
            .map(Floats::width)
            .fold(attn.width(), usize::max);
        let attn = attn.widened(width);
        grads = grads.into_iter().map(|g| g.widened(width)).collect();
        let n_tokens = match &self.n_tokens {
            Some(v) => v[steps.clone()].to_vec(),
            None => vec![n; steps.len()],
        };
        let present = steps.clone().map(|s| self.present(s)).collect();
        let mut block = StepBlock {
            start: steps.start,
            n_tokens,
            present,
            data: BlockData::SelfAttn {
                shape,
                attn,
                grads,
                cut: false,
            },
        };
        block.cut_present();
        Ok(block)
    }

    fn step_layers(
        &self,
        step: usize,
        target: Option<&str>,
    ) -> Result<Option<StepLayers>, EpisodeError> {
        let Layout::SelfAttn { layers, heads, n } = self.layout else {
            return Ok(None);
        };
        // Padding cut by `n_tokens` goes the whole-step way.
        if self.n_tokens.as_ref().is_some_and(|v| v[step] != n) {
            return Ok(None);
        }
        if let Some(t) = target {
            self.check_target(t)?;
        }
        let entry = self.entries(step..step + 1)?.start;
        let tree = self.tree.as_ref();
        let attn = "steps/attn/self".to_string();
        let grad = target.map(|t| join(&join("steps/grad", t), "self"));
        let shape = [layers, heads, n, n];
        let mut unit = None;
        for p in std::iter::once(&attn).chain(grad.as_ref()) {
            // The stored shape of one entry must be the layout's.
            match tree.node(p)? {
                Node::Dataset { shape: s, .. } if s.len() == 5 && s[1..] == shape => {}
                _ => return Ok(None),
            }
            let Some(how) = tree.row_reads(p)? else {
                return Ok(None);
            };
            match unit {
                None => unit = Some(how),
                // Both tensors in one width and cut alike, or the whole-step way.
                Some(seen) if seen == how => {}
                Some(_) => return Ok(None),
            }
        }
        let Some(RowReads {
            elem,
            unit,
            token_rows,
        }) = unit
        else {
            return Ok(None);
        };
        let present = self.present(step).map(|mut idx| {
            idx.retain(|&t| t < n);
            idx
        });
        Ok(Some(StepLayers {
            tree: self.tree.clone(),
            attn,
            grad,
            entry,
            step,
            shape,
            elem,
            unit,
            present,
            token_rows,
        }))
    }

    fn close(&self) {
        self.tree.close();
    }

    fn read_step(&self, step: usize, target: Option<&str>) -> Result<StepTensors, EpisodeError> {
        let attn = self.read_attn("steps/attn", step)?;
        let grad = match target {
            None => None,
            Some(name) => {
                if !self.targets.iter().any(|t| t == name) {
                    return Err(EpisodeError::not_found(
                        &self.address,
                        "target",
                        name,
                        self.targets.clone(),
                    ));
                }
                Some(self.read_attn(&join("steps/grad", name), step)?)
            }
        };
        let n_tokens = match (&self.n_tokens, self.layout) {
            (Some(v), _) => v[step],
            (None, Layout::SelfAttn { n, .. } | Layout::EncDec { n, .. }) => n,
        };
        let present = self.present(step);
        Ok(StepTensors {
            step,
            n_tokens,
            present,
            attn,
            grad,
        })
    }

    fn read_frame(&self, camera: &str, step: usize) -> Result<Frame, EpisodeError> {
        let cam = self
            .cameras
            .iter()
            .find(|c| c.name == camera)
            .ok_or_else(|| {
                EpisodeError::not_found(
                    &self.address,
                    "camera",
                    camera,
                    self.cameras.iter().map(|c| c.name.clone()).collect(),
                )
            })?;
        read_frame_upright(
            self.tree.as_ref(),
            &join("frames", camera),
            camera,
            step,
            cam.origin,
        )
    }

    fn read_series(&self, name: &str) -> Result<Series, EpisodeError> {
        let info = self.series.iter().find(|s| s.name == name).ok_or_else(|| {
            EpisodeError::not_found(
                &self.address,
                "series",
                name,
                self.series.iter().map(|s| s.name.clone()).collect(),
            )
        })?;
        read_series_2d(self.tree.as_ref(), &join("steps", name), info)
    }

    fn read_array(&self, path: &str) -> Result<ArrayD<f64>, EpisodeError> {
        match self.tree.node(path)? {
            Node::Dataset { .. } => self.tree.read_f64(path, Sel::All),
            _ => Err(EpisodeError::missing(
                self.tree.file(),
                format!("dataset '{path}'"),
            )),
        }
    }

    fn read_spatial(&self, map: &SpatialMap, step: usize) -> Result<Array2<f64>, EpisodeError> {
        if !self.spatial.contains(map) {
            return Err(EpisodeError::not_found(
                &self.address,
                "image-space map",
                &format!("{}/{}/{}", map.method, map.target, map.camera),
                self.spatial
                    .iter()
                    .map(|m| format!("{}/{}/{}", m.method, m.target, m.camera))
                    .collect(),
            ));
        }
        let p = join(
            &join(&join("steps/spatial", &map.method), &map.target),
            &map.camera,
        );
        let tree = self.tree.as_ref();
        let a = tree.read_f64(&p, Sel::Index(step))?;
        let mut a: Array2<f64> = a.into_dimensionality().map_err(|e| {
            EpisodeError::invalid(
                tree.file(),
                format!("one step of '{p}'"),
                "[h, w]",
                e.to_string(),
            )
        })?;
        // A map follows its frame's orientation: a camera stored upside down has its maps so.
        let lower = self
            .cameras
            .iter()
            .find(|c| c.name == map.camera)
            .is_some_and(|c| c.origin == Origin::Lower);
        if lower {
            a.invert_axis(Axis(0));
            a = a.as_standard_layout().to_owned();
        }
        Ok(a)
    }

    fn read_reduced(&self, path: &str) -> Result<(Floats, Vec<usize>), EpisodeError> {
        let p = join("steps/reduced", path);
        let tree = self.tree.as_ref();
        let shape = match tree.node(&p)? {
            Node::Dataset { shape, .. } => shape,
            _ => return Err(EpisodeError::missing(tree.file(), format!("dataset '{p}'"))),
        };
        let t = shape.first().copied().unwrap_or(0);
        let (data, step) = tree.read_floats(&p, 0..t)?;
        let mut full = vec![t];
        full.extend(step);
        Ok((data, full))
    }

    fn read_reduced_step(&self, path: &str, step: usize) -> Result<ArrayD<f64>, EpisodeError> {
        let p = join("steps/reduced", path);
        self.tree.read_f64(&p, Sel::Index(step))
    }

    fn read_precomputed(&self, name: &str) -> Result<Precomputed, EpisodeError> {
        if !self.precomputed.iter().any(|p| p == name) {
            return Err(EpisodeError::not_found(
                &self.address,
                "precomputed relevancy",
                name,
                self.precomputed.clone(),
            ));
        }
        let data = self
            .tree
            .read_f64(&join("steps/relevancy", name), Sel::All)?;
        Ok(Precomputed {
            name: name.to_string(),
            data,
        })
    }
}
