//! Episodes built in memory for the app's tests and benchmarks: deterministic synthetic
//! attention (a softmax of a fixed pattern, causal) over BAKU's five tokens, and a LIBERO-demo
//! -like episode without attention.
#![allow(dead_code)]

use std::path::PathBuf;
use std::sync::Arc;

use ndarray::{Array2, Array3, Array4};

use attnscope::episode::{
    Camera, Episode, EpisodeError, Frame, Kind, Layout, MetaValue, Modality, Origin, Precomputed,
    Series, SeriesInfo, Source, StepAttn, StepTensors, Target, Tokens,
};

pub const LABELS: [&str; 5] = ["lang", "agentview", "eye_in_hand", "proprio", "action"];
pub const PROPRIO: [&str; 9] = [
    "joint_0",
    "joint_1",
    "joint_2",
    "joint_3",
    "joint_4",
    "joint_5",
    "joint_6",
    "gripper_l",
    "gripper_r",
];
pub const ACTION: [&str; 7] = ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"];

/// A synthetic source: everything computed from the step number.
#[derive(Debug, Clone)]
pub struct Synth {
    pub address: String,
    pub steps: usize,
    pub layers: usize,
    pub heads: usize,
    pub n: usize,
    pub targets: Vec<String>,
    pub attention: bool,
    /// A step whose attention holds a NaN (an invalid step).
    pub nan_step: Option<usize>,
    pub features: usize,
    pub size: usize,
}

fn pattern(t: usize, l: usize, h: usize, i: usize, j: usize) -> f64 {
    let x =
        (i + 1) as f64 * (j + 2) as f64 * 0.7 + t as f64 * 0.15 + l as f64 * 0.5 + h as f64 * 1.3;
    2.0 * x.cos() + 0.3 * (j as f64)
}

impl Synth {
    pub fn attn(&self, t: usize) -> Array4<f64> {
        let n = self.n;
        let mut a = Array4::<f64>::zeros((self.layers, self.heads, n, n));
        for l in 0..self.layers {
            for h in 0..self.heads {
                for i in 0..n {
                    let row: Vec<f64> = (0..=i).map(|j| pattern(t, l, h, i, j)).collect();
                    let m = row.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                    let e: Vec<f64> = row.iter().map(|x| (x - m).exp()).collect();
                    let s: f64 = e.iter().sum();
                    for j in 0..=i {
                        a[[l, h, i, j]] = e[j] / s;
                    }
                }
            }
        }
        if self.nan_step == Some(t) {
            a[[0, 0, n - 1, 0]] = f64::NAN;
        }
        a
    }
    pub fn grad(&self, t: usize, target: usize) -> Array4<f64> {
        let n = self.n;
        Array4::from_shape_fn((self.layers, self.heads, n, n), |(l, h, i, j)| {
            if j > i {
                0.0
            } else {
                0.5 * ((t + 3 * target) as f64 * 0.2
                    + (i * n + j) as f64 * 0.9
                    + (l + 2 * h) as f64)
                    .sin()
            }
        })
    }
}

impl Source for Synth {
    fn read_step(&self, step: usize, target: Option<&str>) -> Result<StepTensors, EpisodeError> {
        if !self.attention {
            return Err(EpisodeError::Missing {
                path: PathBuf::from(&self.address),
                what: "steps/attn/self".into(),
            });
        }
        let grad = match target {
            None => None,
            Some(t) => {
                let k = self.targets.iter().position(|x| x == t).ok_or_else(|| {
                    EpisodeError::not_found(self.address.clone(), "target", t, self.targets.clone())
                })?;
                Some(StepAttn::SelfAttn(self.grad(step, k)))
            }
        };
        Ok(StepTensors {
            present: None,
            step,
            n_tokens: self.n,
            attn: StepAttn::SelfAttn(self.attn(step)),
            grad,
        })
    }

    fn read_frame(&self, camera: &str, step: usize) -> Result<Frame, EpisodeError> {
        let k = match camera {
            "agentview" => 0usize,
            "eye_in_hand" => 1,
            _ => {
                return Err(EpisodeError::not_found(
                    self.address.clone(),
                    "camera",
                    camera,
                    vec!["agentview".into(), "eye_in_hand".into()],
                ))
            }
        };
        let s = self.size;
        // Four flat quadrants, and a bright square that moves with the step.
        let px = Array3::from_shape_fn((s, s, 3), |(y, x, c)| {
            let sq = step % (s / 2);
            if y >= sq && y < sq + 3 && x >= sq && x < sq + 3 {
                return 250;
            }
            let q = (y >= s / 2) as usize * 2 + (x >= s / 2) as usize;
            [
                [40u8, 90, 160],
                [160, 60, 40],
                [60, 140, 60],
                [120, 120, 30],
            ][(q + k) % 4][c]
        });
        Ok(Frame {
            camera: camera.into(),
            step,
            pixels: px,
        })
    }

    fn read_series(&self, name: &str) -> Result<Series, EpisodeError> {
        let t = self.steps;
        let (cols, data): (Vec<String>, Array2<f64>) = match name {
            "proprio" => (
                PROPRIO.iter().map(|s| s.to_string()).collect(),
                Array2::from_shape_fn((t, 9), |(s, d)| {
                    ((s as f64) * 0.1 + d as f64).sin() * (d + 1) as f64 * 0.1
                }),
            ),
            "action" => (
                ACTION.iter().map(|s| s.to_string()).collect(),
                Array2::from_shape_fn((t, 7), |(s, d)| {
                    if d == 6 {
                        if s < 20 {
                            -1.0
                        } else {
                            1.0
                        }
                    } else {
                        ((s as f64) * 0.2 + d as f64 * 0.7).cos() * 0.5
                    }
                }),
            ),
            "action_features" => (
                (0..self.features)
                    .map(|i| format!("action_features[{i}]"))
                    .collect(),
                Array2::from_shape_fn((t, self.features), |(s, d)| {
                    ((s * 7 + d * 13) % 17) as f64 / 17.0 - 0.5
                }),
            ),
            _ => {
                return Err(EpisodeError::not_found(
                    self.address.clone(),
                    "series",
                    name,
                    vec!["proprio".into(), "action".into()],
                ))
            }
        };
        Ok(Series {
            info: SeriesInfo {
                name: name.into(),
                width: cols.len(),
                rows: 1,
                columns: cols,
            },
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

fn series_info(name: &str, cols: Vec<String>) -> SeriesInfo {
    SeriesInfo {
        name: name.into(),
        width: cols.len(),
        rows: 1,
        columns: cols,
    }
}

fn cameras(size: usize, origin: Origin) -> Vec<Camera> {
    ["agentview", "eye_in_hand"]
        .iter()
        .map(|n| Camera {
            name: n.to_string(),
            height: size,
            width: size,
            channels: 3,
            origin,
        })
        .collect()
}

/// A BAKU-like episode with attention: N = 5, L = 2, H = 2, two targets, 40 steps by default,
/// success from step 30.
pub fn baku_episode(steps: usize) -> Episode {
    baku_episode_with(steps, None)
}

pub fn baku_episode_with(steps: usize, nan_step: Option<usize>) -> Episode {
    let address = "runs/baku_kitchen3_seed0.h5".to_string();
    let targets = vec!["action".to_string(), "action_features".to_string()];
    let src = Synth {
        address: address.clone(),
        steps,
        layers: 2,
        heads: 2,
        n: 5,
        targets: targets.clone(),
        attention: true,
        nan_step,
        features: 16,
        size: 16,
    };
    let tokens = Tokens {
        label: LABELS.iter().map(|s| s.to_string()).collect(),
        modality: vec![
            Modality::Lang,
            Modality::Image,
            Modality::Image,
            Modality::Proprio,
            Modality::Action,
        ],
        camera: vec![
            "".into(),
            "agentview".into(),
            "eye_in_hand".into(),
            "".into(),
            "".into(),
        ],
        patch: vec![None; 5],
        patch_grid: None,
        step_offset: vec![0; 5],
        chunk_index: vec![-1; 5],
        readout: 4,
        file_readout: 4,
        mask: Some("causal".into()),
    };
    let meta = vec![
        (
            "env_name".into(),
            MetaValue::Str("KITCHEN_SCENE3_turn_on_the_stove".into()),
        ),
        (
            "task_name".into(),
            MetaValue::Str("KITCHEN_SCENE3_turn_on_the_stove".into()),
        ),
        ("suite".into(), MetaValue::Str("libero_90".into())),
        ("agent".into(), MetaValue::Str("BAKU".into())),
        (
            "language_instruction".into(),
            MetaValue::Str("turn on the stove and put the moka pot on it".into()),
        ),
        ("seed".into(), MetaValue::Int(0)),
        (
            "checkpoint".into(),
            MetaValue::Str("random init (seed 0)".into()),
        ),
        (
            "recorder".into(),
            MetaValue::Str("attnscope-recorder 0.1".into()),
        ),
    ];
    Episode {
        path: PathBuf::from(&address),
        address,
        kind: Kind::Episode,
        file_size: 1234,
        meta,
        tokens: Some(tokens),
        decoder_tokens: None,
        layout: Some(Layout::SelfAttn {
            layers: 2,
            heads: 2,
            n: 5,
        }),
        targets: vec![
            Target {
                name: "action".into(),
                description: Some("0.5*||a_t||^2 of the predicted action at step t".into()),
                warning: None,
            },
            Target {
                name: "action_features".into(),
                description: Some("0.5*||f_t||^2 of the trunk's output".into()),
                warning: None,
            },
        ],
        steps,
        t: (0..steps as i64).collect(),
        n_tokens: None,
        token_mask: None,
        series: vec![
            series_info("proprio", PROPRIO.iter().map(|s| s.to_string()).collect()),
            series_info("action", ACTION.iter().map(|s| s.to_string()).collect()),
            series_info(
                "action_features",
                (0..16).map(|i| format!("action_features[{i}]")).collect(),
            ),
        ],
        cameras: cameras(16, Origin::Upper),
        precomputed: vec![],
        spatial: Vec::new(),
        faithfulness: None,
        film: Vec::new(),
        reduced: None,
        kept: None,
        layer_tokens: None,
        attributions: Vec::new(),
        success: Some((0..steps).map(|s| s >= 30).collect()),
        incomplete: None,
        source: Arc::new(src),
    }
}

/// A LIBERO demonstration: frames, proprio, actions, no attention.
pub fn libero_demo(steps: usize, index: usize) -> Episode {
    let address = format!("libero_90/KITCHEN_SCENE3_turn_on_the_stove_demo.hdf5#demo_{index}");
    let src = Synth {
        address: address.clone(),
        steps,
        layers: 0,
        heads: 0,
        n: 0,
        targets: vec![],
        attention: false,
        nan_step: None,
        features: 0,
        size: 16,
    };
    Episode {
        path: PathBuf::from("libero_90/KITCHEN_SCENE3_turn_on_the_stove_demo.hdf5"),
        address,
        kind: Kind::LiberoDemo,
        file_size: 99,
        meta: vec![
            (
                "env_name".into(),
                MetaValue::Str("KITCHEN_SCENE3_turn_on_the_stove".into()),
            ),
            (
                "language_instruction".into(),
                MetaValue::Str("turn on the stove and put the moka pot on it".into()),
            ),
        ],
        tokens: None,
        decoder_tokens: None,
        layout: None,
        targets: vec![],
        steps,
        t: (0..steps as i64).collect(),
        n_tokens: None,
        token_mask: None,
        series: vec![
            series_info("proprio", PROPRIO.iter().map(|s| s.to_string()).collect()),
            series_info("action", ACTION.iter().map(|s| s.to_string()).collect()),
        ],
        cameras: cameras(16, Origin::Lower),
        precomputed: vec![],
        spatial: Vec::new(),
        faithfulness: None,
        film: Vec::new(),
        reduced: None,
        kept: None,
        layer_tokens: None,
        attributions: Vec::new(),
        success: Some((0..steps).map(|s| s + 1 == steps).collect()),
        incomplete: None,
        source: Arc::new(src),
    }
}

/// The app's test harness: a TestBackend terminal and an app with halfblock graphics.
pub mod harness {
    use std::time::Duration;

    use crossterm::event::{KeyCode, KeyEvent, KeyModifiers};
    use ratatui::backend::TestBackend;
    use ratatui::layout::Rect;
    use ratatui::Terminal;
    use ratatui_image::picker::Picker;

    use attnscope::episode::Episode;
    use attnscope::tui::{self, App, AppConfig, ColorDepth, Keymap, Theme};

    pub fn app_with(entries: Vec<Episode>, theme: &str, w: u16, h: u16) -> App {
        let theme = Theme::builtin(theme, ColorDepth::TrueColor).expect("theme");
        let mut app = App::new(
            entries,
            AppConfig {
                theme,
                keymap: Keymap::default(),
                picker: Some(Picker::halfblocks()),
                graphics: "halfblocks".into(),
                opener: Box::new(tui::NoOpener),
                saver: Box::new(tui::NoSaver),
                unreadable: Vec::new(),
            },
            Rect::new(0, 0, w, h),
        );
        app.on_resize(w, h);
        settle(&mut app);
        app
    }

    pub fn app(entries: Vec<Episode>, w: u16, h: u16) -> App {
        app_with(entries, "dark", w, h)
    }

    pub fn settle(app: &mut App) {
        assert!(
            app.settle(Duration::from_secs(30)),
            "the worker did not finish"
        );
    }

    pub fn key(app: &mut App, code: KeyCode) {
        app.on_key(KeyEvent::new(code, KeyModifiers::NONE));
    }

    /// Types a sequence: plain characters, or `<left>`, `<enter>`, `<esc>`, `<pgdn>`, ...
    pub fn keys(app: &mut App, seq: &str) {
        let mut rest = seq;
        while !rest.is_empty() {
            if let Some(r) = rest.strip_prefix('<') {
                let end = r.find('>').expect("closing >");
                let name = &r[..end];
                let k = attnscope::tui::keymap::Key::parse(name).expect("key name");
                app.on_key(KeyEvent::new(k.code, k.mods));
                rest = &r[end + 1..];
            } else {
                let c = rest.chars().next().unwrap();
                app.on_key(KeyEvent::new(KeyCode::Char(c), KeyModifiers::NONE));
                rest = &rest[c.len_utf8()..];
            }
        }
    }

    pub fn draw(app: &App) -> ratatui::buffer::Buffer {
        let (w, h) = (app.area().width, app.area().height);
        let mut t = Terminal::new(TestBackend::new(w, h)).expect("terminal");
        t.draw(|f| tui::draw(app, f)).expect("draw");
        t.backend().buffer().clone()
    }

    pub fn screen(app: &App) -> String {
        tui::snapshot::render(&draw(app))
    }

    pub fn text(app: &App) -> String {
        tui::snapshot::text(&draw(app))
    }
}

/// An episode whose agentview tokens are a 4 × 4 grid of image patches: N = 19 (lang, 16
/// patches, proprio, action), L = 1, H = 2, one target. Many tokens: shown grouped.
pub fn patch_episode(steps: usize) -> Episode {
    let address = "runs/vit_patches.h5".to_string();
    let n = 19;
    let src = Synth {
        address: address.clone(),
        steps,
        layers: 1,
        heads: 2,
        n,
        targets: vec!["action".into()],
        attention: true,
        nan_step: None,
        features: 4,
        size: 16,
    };
    let mut label = vec!["lang".to_string()];
    let mut modality = vec![Modality::Lang];
    let mut camera = vec![String::new()];
    let mut patch = vec![None];
    for r in 0..4 {
        for c in 0..4 {
            label.push(format!("av_{r}{c}"));
            modality.push(Modality::Image);
            camera.push("agentview".into());
            patch.push(Some((r, c)));
        }
    }
    for (l, m) in [("proprio", Modality::Proprio), ("action", Modality::Action)] {
        label.push(l.into());
        modality.push(m);
        camera.push(String::new());
        patch.push(None);
    }
    let tokens = Tokens {
        label,
        modality,
        camera,
        patch,
        patch_grid: Some((4, 4)),
        step_offset: vec![0; n],
        chunk_index: vec![-1; n],
        readout: n - 1,
        file_readout: n - 1,
        mask: Some("causal".into()),
    };
    Episode {
        path: PathBuf::from(&address),
        address,
        kind: Kind::Episode,
        file_size: 1,
        meta: vec![("task_name".into(), MetaValue::Str("patch test".into()))],
        tokens: Some(tokens),
        decoder_tokens: None,
        layout: Some(Layout::SelfAttn {
            layers: 1,
            heads: 2,
            n,
        }),
        targets: vec![Target {
            name: "action".into(),
            description: None,
            warning: None,
        }],
        steps,
        t: (0..steps as i64).collect(),
        n_tokens: None,
        token_mask: None,
        series: vec![],
        cameras: cameras(16, Origin::Upper).into_iter().take(1).collect(),
        precomputed: vec![],
        spatial: Vec::new(),
        faithfulness: None,
        film: Vec::new(),
        reduced: None,
        kept: None,
        layer_tokens: None,
        attributions: Vec::new(),
        success: None,
        incomplete: None,
        source: Arc::new(src),
    }
}
