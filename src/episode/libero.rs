//! LIBERO / robomimic demonstration files (`*_demo.hdf5`): each `data/demo_<i>` is an episode
//! without attention, addressed as `FILE#demo_<i>`.
//!
//! Frames `obs/agentview_rgb` and `obs/eye_in_hand_rgb` are stored upside down (`data` attr
//! `macros_image_convention` = `opengl`) and shown upright; `obs/joint_states` +
//! `obs/gripper_states` are the proprio; `actions`, `rewards`, `dones` (as success); `data`
//! attrs `env_name` and `problem_info` (JSON with `language_instruction`). The actions are named
//! `dx, dy, dz, droll, dpitch, dyaw, gripper` where `env_args` says the controller takes deltas
//! (`control_delta`, as LIBERO's OSC_POSE does), `x ... yaw, gripper` otherwise.

use std::path::Path;
use std::sync::Arc;

use ndarray::{concatenate, Array2, Axis};

use super::format::{meta_value, read_frame_upright, read_series_2d};
use super::hdf5file::H5Tree;
use super::tree::{join, Dtype, Node, Sel, Tree};
use super::{
    Camera, Episode, EpisodeError, Frame, Kind, MetaValue, Origin, Precomputed, Series, SeriesInfo,
    Source, StepTensors,
};

const CAMERAS: [(&str, &str); 2] = [
    ("agentview", "obs/agentview_rgb"),
    ("eye_in_hand", "obs/eye_in_hand_rgb"),
];

/// Whether an HDF5 file is a demonstration file: a `data` group of `demo_<i>` groups and no
/// episode `format` attr.
pub fn is_demo_file(path: &Path) -> Result<bool, EpisodeError> {
    let tree = H5Tree::open(path)?;
    is_demo_tree(&tree)
}

/// Whether an open HDF5 file is a demonstration file.
pub fn is_demo_tree(tree: &dyn Tree) -> Result<bool, EpisodeError> {
    if tree.attr("", "format")?.is_some() {
        return Ok(false);
    }
    if tree.node("data")? != Node::Group {
        return Ok(false);
    }
    Ok(tree.members("data")?.iter().any(|m| m.starts_with("demo_")))
}

fn demo_number(name: &str) -> Option<u64> {
    name.strip_prefix("demo_").and_then(|n| n.parse().ok())
}

/// Opens every demo of a file (ordered by number), or the one `demo` names.
pub fn open(path: &Path, demo: Option<&str>) -> Result<Vec<Episode>, EpisodeError> {
    open_tree(Arc::new(H5Tree::open(path)?), demo)
}

/// Opens the demos of an open file.
pub fn open_tree(tree: Arc<H5Tree>, demo: Option<&str>) -> Result<Vec<Episode>, EpisodeError> {
    let path = tree.file().to_path_buf();
    let path = path.as_path();
    let file_size = tree.file_size;
    if !is_demo_tree(tree.as_ref())? {
        return Err(EpisodeError::NotAnEpisode {
            path: path.to_path_buf(),
            reason: "it has neither an episode 'format' attr nor a 'data' group of demo_<i> \
                     groups (a LIBERO demonstration file)"
                .into(),
        });
    }
    let mut demos: Vec<String> = tree
        .members("data")?
        .into_iter()
        .filter(|m| m.starts_with("demo_"))
        .collect();
    demos.sort_by_key(|d| (demo_number(d).unwrap_or(u64::MAX), d.clone()));
    if let Some(want) = demo {
        if !demos.iter().any(|d| d == want) {
            return Err(EpisodeError::not_found(
                path.display().to_string(),
                "demo",
                want,
                demos,
            ));
        }
        demos = vec![want.to_string()];
    }
    let common = common_meta(tree.as_ref())?;
    let eps = demos
        .iter()
        .map(|d| open_demo(tree.clone(), file_size, d, &common))
        .collect();
    tree.close();
    eps
}

struct Common {
    meta: Vec<(String, MetaValue)>,
    origin: Origin,
    /// Whether `env_args` says the controller takes deltas (`control_delta`).
    control_delta: Option<bool>,
}

/// What `data` attr `env_args` says of the controller's actions: LIBERO's create_dataset.py
/// writes `{"type", "env_name", "problem_name", "bddl_file", "env_kwargs"}`, the env kwargs
/// holding robosuite's `controller_configs` (`"control_delta": true` for LIBERO's OSC_POSE;
/// robosuite 1.5 moves it under `body_parts.<arm>`, or says `"input_type": "delta"`).
/// Without `controller_configs`, LIBERO's env kwarg `"controller": "OSC_POSE"` (what
/// `OffScreenRenderEnv` takes: LIBERO's ControlEnv loads robosuite's default config of that
/// controller, `"control_delta": true` for OSC_POSE and OSC_POSITION) says deltas too.
/// `None` where it says nothing (or is not JSON: the names are all it is read for).
fn control_delta(env_args: &str) -> Option<bool> {
    fn find(v: &serde_json::Value) -> Option<bool> {
        let obj = v.as_object()?;
        if let Some(b) = obj.get("control_delta").and_then(|x| x.as_bool()) {
            return Some(b);
        }
        match obj.get("input_type").and_then(|x| x.as_str()) {
            Some("delta") => return Some(true),
            Some("absolute") => return Some(false),
            _ => {}
        }
        obj.values().find_map(find)
    }
    let v: serde_json::Value = serde_json::from_str(env_args).ok()?;
    let kwargs = v.get("env_kwargs")?;
    match kwargs.get("controller_configs") {
        Some(c) => find(c),
        None => match kwargs.get("controller").and_then(|x| x.as_str()) {
            Some("OSC_POSE" | "OSC_POSITION") => Some(true),
            _ => None,
        },
    }
}

/// The controller `env_args` names (`OSC_POSE`).
fn controller_type(env_args: &str) -> Option<String> {
    let v: serde_json::Value = serde_json::from_str(env_args).ok()?;
    let kwargs = v.get("env_kwargs")?;
    let t = match kwargs.get("controller_configs") {
        Some(c) => c.get("type")?,
        None => kwargs.get("controller")?,
    };
    t.as_str().map(str::to_string)
}

/// The names of a LIBERO action of `width` columns: OSC_POSE's end-effector pose and the
/// gripper, as deltas (`dx` ... `dyaw`) where `env_args` says the controller takes them.
fn action_names(width: usize, delta: Option<bool>) -> Vec<String> {
    let names: [&str; 7] = if delta == Some(true) {
        ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"]
    } else {
        ["x", "y", "z", "roll", "pitch", "yaw", "gripper"]
    };
    if width == names.len() {
        names.iter().map(|s| s.to_string()).collect()
    } else {
        (0..width).map(|i| format!("action[{i}]")).collect()
    }
}

fn common_meta(tree: &dyn Tree) -> Result<Common, EpisodeError> {
    let mut meta = Vec::new();
    let attrs = tree.attrs("data")?;
    let get = |k: &str| attrs.iter().find(|(n, _)| n == k).map(|(_, v)| v.clone());
    let env = get("env_name").and_then(|a| a.as_str().map(str::to_string));
    let task = tree.file().file_name().and_then(|f| f.to_str()).map(|f| {
        f.trim_end_matches(".hdf5")
            .trim_end_matches(".h5")
            .trim_end_matches("_demo")
            .to_string()
    });
    if let Some(e) = &env {
        meta.push(("env_name".to_string(), MetaValue::Str(e.clone())));
    }
    if let Some(t) = task.or(env) {
        meta.push(("task_name".to_string(), MetaValue::Str(t)));
    }
    if let Some(info) = get("problem_info").and_then(|a| a.as_str().map(str::to_string)) {
        match serde_json::from_str::<serde_json::Value>(&info) {
            Ok(v) => {
                if let Some(li) = v.get("language_instruction").and_then(|x| x.as_str()) {
                    meta.push((
                        "language_instruction".to_string(),
                        MetaValue::Str(li.trim().to_string()),
                    ));
                }
                if let Some(p) = v.get("problem_name").and_then(|x| x.as_str()) {
                    meta.push(("problem_name".into(), MetaValue::Str(p.to_string())));
                }
            }
            Err(e) => {
                return Err(EpisodeError::invalid(
                    tree.file(),
                    "attr 'problem_info' of 'data'",
                    "JSON with 'language_instruction'",
                    format!("unparsable JSON ({e})"),
                ))
            }
        }
    }
    if let Some(b) = get("bddl_file_name").and_then(|a| a.as_str().map(str::to_string)) {
        if let Some(suite) = b
            .split('/')
            .rev()
            .nth(1)
            .filter(|s| s.starts_with("libero"))
        {
            meta.push(("suite".into(), MetaValue::Str(suite.to_string())));
        }
        meta.push(("bddl_file_name".into(), MetaValue::Str(b)));
    }
    let origin = match get("macros_image_convention")
        .and_then(|a| a.as_str().map(str::to_string))
        .as_deref()
    {
        Some("opencv") => Origin::Upper,
        // LIBERO's default (and what files without the attr hold) is OpenGL order.
        _ => Origin::Lower,
    };
    let env_args = get("env_args").and_then(|a| a.as_str().map(str::to_string));
    let control_delta = env_args.as_deref().and_then(control_delta);
    if let Some(kind) = env_args.as_deref().and_then(controller_type) {
        let how = match control_delta {
            Some(true) => " (actions are deltas)",
            Some(false) => " (actions are absolute)",
            None => "",
        };
        meta.push(("controller".into(), MetaValue::Str(format!("{kind}{how}"))));
    }
    for (k, v) in &attrs {
        if !matches!(
            k.as_str(),
            "env_name" | "problem_info" | "bddl_file_name" | "env_args"
        ) {
            meta.push((k.clone(), meta_value(v)));
        }
    }
    Ok(Common {
        meta,
        origin,
        control_delta,
    })
}

#[derive(Debug)]
struct DemoSource {
    tree: Arc<H5Tree>,
    address: String,
    demo: String,
    cameras: Vec<Camera>,
    series: Vec<SeriesInfo>,
    /// Paths of the datasets that make up each series.
    parts: Vec<Vec<String>>,
}

fn shape(tree: &dyn Tree, p: &str) -> Result<Option<(Vec<usize>, Dtype)>, EpisodeError> {
    Ok(match tree.node(p)? {
        Node::Dataset { shape, dtype } => Some((shape, dtype)),
        _ => None,
    })
}

fn open_demo(
    tree: Arc<H5Tree>,
    file_size: u64,
    demo: &str,
    common: &Common,
) -> Result<Episode, EpisodeError> {
    let tr: &dyn Tree = tree.as_ref();
    let file = tr.file().to_path_buf();
    let g = join("data", demo);
    let address = format!("{}#{demo}", file.display());
    let mismatch =
        |a: &str, a_shape: &[usize], b: &str, b_shape: &[usize]| EpisodeError::ShapeMismatch {
            path: file.clone(),
            a: a.to_string(),
            a_shape: a_shape.to_vec(),
            b: b.to_string(),
            b_shape: b_shape.to_vec(),
            reason: "every [T, ...] dataset of a demo has the same T".into(),
        };
    let actions = join(&g, "actions");
    let (a_shape, _) = shape(tr, &actions)?
        .ok_or_else(|| EpisodeError::missing(&file, format!("dataset '{actions}'")))?;
    if a_shape.len() != 2 {
        return Err(EpisodeError::invalid(
            &file,
            format!("dataset '{actions}'"),
            "[T, A]",
            format!("shape {a_shape:?}"),
        ));
    }
    let t = a_shape[0];
    let mut cameras = Vec::new();
    for (name, rel) in CAMERAS {
        let p = join(&g, rel);
        if let Some((s, dtype)) = shape(tr, &p)? {
            if dtype != Dtype::UInt(1) || !(s.len() == 4 && s[3] == 3 || s.len() == 3) {
                return Err(EpisodeError::invalid(
                    &file,
                    format!("dataset '{p}'"),
                    "uint8 [T, H, W, 3]",
                    format!("{} {s:?}", dtype.describe()),
                ));
            }
            if s[0] != t {
                return Err(mismatch(&p, &s, &actions, &a_shape));
            }
            cameras.push(Camera {
                name: name.to_string(),
                height: s[1],
                width: s[2],
                channels: if s.len() == 4 { 3 } else { 1 },
                origin: common.origin,
            });
        }
    }
    let mut series = Vec::new();
    let mut parts = Vec::new();
    // Proprio: joints then gripper, as BAKU takes them.
    let mut proprio_cols = Vec::new();
    let mut proprio_parts = Vec::new();
    for (rel, stem) in [
        ("obs/joint_states", "joint"),
        ("obs/gripper_states", "gripper"),
    ] {
        let p = join(&g, rel);
        if let Some((s, _)) = shape(tr, &p)? {
            if s.first() != Some(&t) {
                return Err(mismatch(&p, &s, &actions, &a_shape));
            }
            let w = s.get(1).copied().unwrap_or(1);
            proprio_cols.extend((0..w).map(|i| format!("{stem}_{i}")));
            proprio_parts.push(p);
        }
    }
    if !proprio_parts.is_empty() {
        series.push(SeriesInfo {
            name: "proprio".into(),
            width: proprio_cols.len(),
            rows: 1,
            columns: proprio_cols,
        });
        parts.push(proprio_parts);
    }
    series.push(SeriesInfo {
        name: "action".into(),
        width: a_shape[1],
        rows: 1,
        columns: action_names(a_shape[1], common.control_delta),
    });
    parts.push(vec![actions.clone()]);
    let mut success = None;
    for (rel, name) in [("rewards", "reward"), ("dones", "success")] {
        let p = join(&g, rel);
        if let Some((s, _)) = shape(tr, &p)? {
            if s.first() != Some(&t) || s.len() > 1 {
                return Err(mismatch(&p, &s, &actions, &a_shape));
            }
            if name == "success" {
                let v = tr.read_f64(&p, Sel::All)?;
                success = Some(v.iter().map(|&x| x != 0.0).collect::<Vec<bool>>());
            }
            series.push(SeriesInfo {
                name: name.into(),
                width: 1,
                rows: 1,
                columns: vec![name.into()],
            });
            parts.push(vec![p]);
        }
    }
    let mut meta = common.meta.clone();
    meta.push(("demo".into(), MetaValue::Str(demo.to_string())));
    let source = DemoSource {
        tree: tree.clone(),
        address: address.clone(),
        demo: demo.to_string(),
        cameras: cameras.clone(),
        series: series.clone(),
        parts,
    };
    Ok(Episode {
        path: file,
        address,
        kind: Kind::LiberoDemo,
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

impl Source for DemoSource {
    fn read_step(&self, _step: usize, _target: Option<&str>) -> Result<StepTensors, EpisodeError> {
        Err(EpisodeError::BadAddress {
            address: self.address.clone(),
            reason: "a LIBERO demonstration has no attention".into(),
        })
    }

    fn read_frame(&self, camera: &str, step: usize) -> Result<Frame, EpisodeError> {
        let cam = self
            .cameras
            .iter()
            .find(|c| c.name == camera)
            .ok_or_else(|| {
                EpisodeError::not_found(
                    self.address.clone(),
                    "camera",
                    camera,
                    self.cameras.iter().map(|c| c.name.clone()).collect(),
                )
            })?;
        let rel = CAMERAS
            .iter()
            .find(|(n, _)| *n == camera)
            .map(|(_, r)| *r)
            .unwrap_or_default();
        let p = join(&join("data", &self.demo), rel);
        read_frame_upright(self.tree.as_ref(), &p, camera, step, cam.origin)
    }

    fn read_series(&self, name: &str) -> Result<Series, EpisodeError> {
        let i = self
            .series
            .iter()
            .position(|s| s.name == name)
            .ok_or_else(|| {
                EpisodeError::not_found(
                    self.address.clone(),
                    "series",
                    name,
                    self.series.iter().map(|s| s.name.clone()).collect(),
                )
            })?;
        let info = &self.series[i];
        let mut blocks: Vec<Array2<f64>> = Vec::new();
        for p in &self.parts[i] {
            let tree: &dyn Tree = self.tree.as_ref();
            let w = match tree.node(p)? {
                Node::Dataset { shape, .. } => shape.get(1).copied().unwrap_or(1),
                _ => return Err(EpisodeError::missing(tree.file(), format!("dataset '{p}'"))),
            };
            let part_info = SeriesInfo {
                name: p.clone(),
                width: w,
                rows: 1,
                columns: Vec::new(),
            };
            blocks.push(read_series_2d(tree, p, &part_info)?.data);
        }
        let views: Vec<_> = blocks.iter().map(|b| b.view()).collect();
        let data = concatenate(Axis(1), &views).map_err(|e| {
            EpisodeError::invalid(
                self.tree.file(),
                name,
                "columns of equal length",
                e.to_string(),
            )
        })?;
        Ok(Series {
            info: info.clone(),
            data,
        })
    }

    fn read_precomputed(&self, name: &str) -> Result<Precomputed, EpisodeError> {
        Err(EpisodeError::not_found(
            self.address.clone(),
            "precomputed relevancy",
            name,
            Vec::new(),
        ))
    }
}
