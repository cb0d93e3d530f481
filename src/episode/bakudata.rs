//! BAKU's LIBERO data pickles (`baku/data_generation/generate_libero.py`): one pickle per task,
//! `{"observations": [per demo: {"pixels", "pixels_egocentric", "joint_states", "eef_states",
//! "gripper_states", "robot_states"}], "states": [...], "actions": [...], "rewards": [...],
//! "task_emb": [384]}`, images HWC, upright (BAKU flips LIBERO's OpenGL frames when it writes
//! them). Each demonstration is an episode without attention, `FILE.pkl#demo_<i>`: frames from
//! `pixels` and `pixels_egocentric` (BAKU's own pixel keys), proprio = joint + gripper states
//! (BAKU's `proprioceptive`), actions, rewards, success from the rewards, the task from the file
//! name, the embedding kept in the metadata.
//!
//! Decoded by the same pickle machine as every pickle (it never executes anything); the whole
//! file is in memory, shared by its demonstrations.

use std::path::Path;
use std::sync::Arc;

use ndarray::{concatenate, Array2, Array3, ArrayD, Axis, Ix2};

use super::pickle::{NdArray, Value};
use super::{
    Camera, Episode, EpisodeError, Frame, Kind, MetaValue, Origin, Precomputed, Series, SeriesInfo,
    Source, StepTensors,
};

/// The camera keys of a demonstration's observations, as BAKU names them.
const CAMERAS: [&str; 2] = ["pixels", "pixels_egocentric"];
const PROPRIO: [&str; 2] = ["joint_states", "gripper_states"];

/// Whether a decoded pickle is a BAKU data pickle: a dict with lists under `observations` and
/// `actions` (and no `format`: an attnscope episode says what it is).
pub fn is_baku_data(root: &Value) -> bool {
    root.get("format").is_none()
        && root.get("observations").and_then(Value::as_list).is_some()
        && root.get("actions").and_then(Value::as_list).is_some()
}

/// The task of a data pickle from its file name (`KITCHEN_SCENE1_open_the_top_drawer.pkl`),
/// and the instruction LIBERO derives from it (the words after the scene).
fn task_of(path: &Path) -> (String, String) {
    let stem = path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let stem = stem.strip_suffix("_demo").unwrap_or(&stem).to_string();
    let words: Vec<&str> = stem.split('_').collect();
    let start = words
        .iter()
        .position(|w| w.starts_with("SCENE"))
        .map(|i| i + 1)
        .unwrap_or(0);
    let instruction = words[start..]
        .iter()
        .filter(|w| {
            !w.chars()
                .all(|c| c.is_ascii_uppercase() || c.is_ascii_digit())
        })
        .copied()
        .collect::<Vec<_>>()
        .join(" ");
    (stem, instruction)
}

fn invalid(path: &Path, what: String, expected: &str, found: String) -> EpisodeError {
    EpisodeError::invalid(path, what, expected, found)
}

/// An array entry of a demonstration.
fn array<'a>(path: &Path, v: &'a Value, what: &str) -> Result<&'a NdArray, EpisodeError> {
    v.as_array().ok_or_else(|| {
        invalid(
            path,
            what.to_string(),
            "a NumPy array",
            v.type_name().to_string(),
        )
    })
}

/// Opens the demonstrations of a decoded BAKU data pickle: all of them, or `#demo_<i>`.
pub fn open(
    path: &Path,
    root: Value,
    fragment: Option<&str>,
    file_size: u64,
) -> Result<Vec<Episode>, EpisodeError> {
    let root = Arc::new(root);
    let n = root
        .get("observations")
        .and_then(Value::as_list)
        .map_or(0, |l| l.len());
    let pick: Vec<usize> = match fragment {
        None => (0..n).collect(),
        Some(f) => {
            let i = f
                .strip_prefix("demo_")
                .and_then(|i| i.parse::<usize>().ok())
                .filter(|&i| i < n)
                .ok_or_else(|| EpisodeError::BadAddress {
                    address: format!("{}#{f}", path.display()),
                    reason: format!(
                        "a BAKU data pickle names its demonstrations demo_0..demo_{} ({n} in \
                         this file)",
                        n.saturating_sub(1)
                    ),
                })?;
            vec![i]
        }
    };
    pick.into_iter()
        .map(|i| open_demo(path, root.clone(), i, file_size))
        .collect()
}

fn open_demo(
    path: &Path,
    root: Arc<Value>,
    demo: usize,
    file_size: u64,
) -> Result<Episode, EpisodeError> {
    let address = format!("{}#demo_{demo}", path.display());
    let list = |key: &str| -> Result<&Value, EpisodeError> {
        root.get(key)
            .and_then(Value::as_list)
            .and_then(|l| l.get(demo))
            .ok_or_else(|| EpisodeError::missing(path, format!("key '{key}' item {demo}")))
    };
    let obs = list("observations")?;
    if !obs.is_dict() {
        return Err(invalid(
            path,
            format!("key 'observations' item {demo}"),
            "a dict of arrays",
            obs.type_name().to_string(),
        ));
    }
    let actions = array(
        path,
        list("actions")?,
        &format!("key 'actions' item {demo}"),
    )?;
    if actions.ndim() != 2 {
        return Err(invalid(
            path,
            format!("key 'actions' item {demo}"),
            "[T, A]",
            format!("shape {:?}", actions.shape()),
        ));
    }
    let t = actions.shape()[0];
    let same_t = |what: String, shape: &[usize]| -> Result<(), EpisodeError> {
        if shape.first() != Some(&t) {
            return Err(EpisodeError::ShapeMismatch {
                path: path.to_path_buf(),
                a: what,
                a_shape: shape.to_vec(),
                b: format!("'actions' item {demo}"),
                b_shape: actions.shape().to_vec(),
                reason: "every [T, ...] array of a demonstration has the same T".into(),
            });
        }
        Ok(())
    };
    let mut cameras = Vec::new();
    for key in CAMERAS {
        let Some(v) = obs.get(key) else { continue };
        let what = format!("'observations' item {demo} key '{key}'");
        let a = array(path, v, &what)?;
        let s = a.shape();
        if a.dtype().name() != "uint8" || s.len() != 4 || !(s[3] == 3 || s[3] == 1) {
            return Err(invalid(
                path,
                what,
                "uint8 [T, H, W, 3]",
                format!("{} {s:?}", a.dtype().name()),
            ));
        }
        same_t(what, s)?;
        cameras.push(Camera {
            name: key.to_string(),
            height: s[1],
            width: s[2],
            channels: s[3],
            origin: Origin::Upper,
        });
    }
    let mut series = Vec::new();
    let mut proprio_cols = Vec::new();
    for key in PROPRIO {
        if let Some(v) = obs.get(key) {
            let what = format!("'observations' item {demo} key '{key}'");
            let a = array(path, v, &what)?;
            same_t(what, a.shape())?;
            let w = a.shape().get(1).copied().unwrap_or(1);
            let stem = key.trim_end_matches("_states");
            proprio_cols.extend((0..w).map(|i| format!("{stem}_{i}")));
        }
    }
    if !proprio_cols.is_empty() {
        series.push(SeriesInfo::plain("proprio", proprio_cols));
    }
    let aw = actions.shape()[1];
    let names = ["x", "y", "z", "roll", "pitch", "yaw", "gripper"];
    series.push(SeriesInfo::plain(
        "action",
        if aw == 7 {
            names.iter().map(|s| s.to_string()).collect()
        } else {
            (0..aw).map(|i| format!("action[{i}]")).collect()
        },
    ));
    let mut success = None;
    if let Ok(r) = list("rewards") {
        let what = format!("key 'rewards' item {demo}");
        let a = array(path, r, &what)?;
        same_t(what.clone(), a.shape())?;
        let v = a
            .to_f64()
            .map_err(|e| invalid(path, what, "numbers", e.to_string()))?;
        // BAKU's rewards are LIBERO's: 1 once the goal is reached.
        success = Some(v.iter().map(|&x| x > 0.0).collect::<Vec<bool>>());
        series.push(SeriesInfo::plain("reward", vec!["reward".into()]));
    }
    if let Ok(s) = list("states") {
        let what = format!("key 'states' item {demo}");
        let a = array(path, s, &what)?;
        same_t(what, a.shape())?;
        let w = a.shape().get(1).copied().unwrap_or(1);
        series.push(SeriesInfo::plain(
            "states",
            (0..w).map(|i| format!("state[{i}]")).collect(),
        ));
    }
    let (task, instruction) = task_of(path);
    let mut meta = vec![
        ("task_name".to_string(), MetaValue::Str(task)),
        (
            "language_instruction".to_string(),
            MetaValue::Str(instruction),
        ),
        (
            "agent".to_string(),
            MetaValue::Str("BAKU demonstrations (data pickle)".into()),
        ),
    ];
    if let Some(suite) = path
        .parent()
        .and_then(|p| p.file_name())
        .map(|s| s.to_string_lossy().into_owned())
    {
        meta.push(("suite".into(), MetaValue::Str(suite)));
    }
    meta.push(("demo".into(), MetaValue::Str(format!("demo_{demo}"))));
    if let Some(e) = root.get("task_emb").and_then(Value::as_array) {
        let v = e.to_f64().unwrap_or_default();
        let norm = v.iter().map(|x| x * x).sum::<f64>().sqrt();
        let head: Vec<String> = v.iter().take(4).map(|x| format!("{x:.4}")).collect();
        meta.push((
            "task_emb".into(),
            MetaValue::Other(format!(
                "{} {:?}, |e| = {norm:.4}: [{}, ...]",
                e.dtype().name(),
                e.shape(),
                head.join(", ")
            )),
        ));
    }
    let source = BakuSource {
        path: path.to_path_buf(),
        address: address.clone(),
        root,
        demo,
    };
    Ok(Episode {
        path: path.to_path_buf(),
        address,
        kind: Kind::BakuDemo,
        file_size,
        meta,
        tokens: None,
        decoder_tokens: None,
        layout: None,
        targets: Vec::new(),
        steps: t,
        t: (0..t as i64).collect(),
        n_tokens: None,
        token_mask: None,
        series,
        cameras,
        precomputed: Vec::new(),
        spatial: Vec::new(),
        faithfulness: None,
        film: Vec::new(),
        reduced: None,
        kept: None,
        layer_tokens: None,
        attributions: Vec::new(),
        success,
        incomplete: None,
        source: Arc::new(source),
    })
}

#[derive(Debug)]
struct BakuSource {
    path: std::path::PathBuf,
    address: String,
    root: Arc<Value>,
    demo: usize,
}

impl BakuSource {
    fn obs(&self, key: &str) -> Result<&NdArray, EpisodeError> {
        self.root
            .get("observations")
            .and_then(Value::as_list)
            .and_then(|l| l.get(self.demo))
            .and_then(|o| o.get(key))
            .and_then(Value::as_array)
            .ok_or_else(|| {
                EpisodeError::missing(
                    &self.path,
                    format!("key '{key}' of 'observations' item {}", self.demo),
                )
            })
    }
    fn item(&self, key: &str) -> Result<&NdArray, EpisodeError> {
        self.root
            .get(key)
            .and_then(Value::as_list)
            .and_then(|l| l.get(self.demo))
            .and_then(Value::as_array)
            .ok_or_else(|| {
                EpisodeError::missing(&self.path, format!("key '{key}' item {}", self.demo))
            })
    }
    fn to_2d(&self, a: &NdArray, what: &str) -> Result<Array2<f64>, EpisodeError> {
        let v: ArrayD<f64> = a
            .to_f64()
            .map_err(|e| EpisodeError::invalid(&self.path, what, "numbers", e.to_string()))?;
        let t = v.shape().first().copied().unwrap_or(0);
        let w = v.len().checked_div(t).unwrap_or(0);
        v.into_shape_with_order((t, w))
            .map_err(|e| EpisodeError::invalid(&self.path, what, "[T, D]", e.to_string()))?
            .into_dimensionality::<Ix2>()
            .map_err(|e| EpisodeError::invalid(&self.path, what, "[T, D]", e.to_string()))
    }
}

impl Source for BakuSource {
    fn read_step(&self, _step: usize, _target: Option<&str>) -> Result<StepTensors, EpisodeError> {
        Err(EpisodeError::BadAddress {
            address: self.address.clone(),
            reason: "a BAKU demonstration has no attention".into(),
        })
    }

    fn read_frame(&self, camera: &str, step: usize) -> Result<Frame, EpisodeError> {
        if !CAMERAS.contains(&camera) {
            return Err(EpisodeError::not_found(
                self.address.clone(),
                "camera",
                camera,
                CAMERAS.iter().map(|c| c.to_string()).collect(),
            ));
        }
        let a = self.obs(camera)?;
        let what = format!("'observations' item {} key '{camera}'", self.demo);
        let v = a.to_u8_at(step).map_err(|e| {
            EpisodeError::invalid(
                &self.path,
                what.clone(),
                "uint8 [T, H, W, 3]",
                e.to_string(),
            )
        })?;
        let pixels: Array3<u8> = v
            .into_dimensionality()
            .map_err(|e| EpisodeError::invalid(&self.path, what, "[H, W, C]", e.to_string()))?;
        Ok(Frame {
            camera: camera.to_string(),
            step,
            pixels,
        })
    }

    fn read_series(&self, name: &str) -> Result<Series, EpisodeError> {
        let (data, columns) = match name {
            "proprio" => {
                let mut blocks = Vec::new();
                let mut cols = Vec::new();
                for key in PROPRIO {
                    if let Ok(a) = self.obs(key) {
                        let b = self.to_2d(a, key)?;
                        let stem = key.trim_end_matches("_states");
                        cols.extend((0..b.ncols()).map(|i| format!("{stem}_{i}")));
                        blocks.push(b);
                    }
                }
                let views: Vec<_> = blocks.iter().map(|b| b.view()).collect();
                let data = concatenate(Axis(1), &views).map_err(|e| {
                    EpisodeError::invalid(
                        &self.path,
                        "proprio",
                        "[T, D] blocks of one T",
                        e.to_string(),
                    )
                })?;
                (data, cols)
            }
            "action" | "reward" | "states" => {
                let key = match name {
                    "action" => "actions",
                    "reward" => "rewards",
                    _ => "states",
                };
                let data = self.to_2d(self.item(key)?, key)?;
                let cols = match name {
                    "action" if data.ncols() == 7 => {
                        ["x", "y", "z", "roll", "pitch", "yaw", "gripper"]
                            .iter()
                            .map(|s| s.to_string())
                            .collect()
                    }
                    "reward" => vec!["reward".to_string()],
                    "states" => (0..data.ncols()).map(|i| format!("state[{i}]")).collect(),
                    _ => (0..data.ncols()).map(|i| format!("action[{i}]")).collect(),
                };
                (data, cols)
            }
            other => {
                return Err(EpisodeError::not_found(
                    self.address.clone(),
                    "series",
                    other,
                    ["proprio", "action", "reward", "states"]
                        .iter()
                        .map(|s| s.to_string())
                        .collect(),
                ))
            }
        };
        Ok(Series {
            info: SeriesInfo::plain(name, columns),
            data,
        })
    }

    fn read_precomputed(&self, name: &str) -> Result<Precomputed, EpisodeError> {
        Err(EpisodeError::not_found(
            self.address.clone(),
            "precomputed relevancy",
            name,
            vec![],
        ))
    }
}
