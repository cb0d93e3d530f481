//! LeRobot datasets (codebase v2.0, v2.1 and v3.0) from a local folder: each episode is an
//! episode without attention, addressed as `ROOT#episode_<i>`.
//!
//! - [`info`]: `meta/info.json`, read tolerantly (fps int or float, every form of `names`,
//!   `info`/`video_info`, unknown keys ignored);
//! - the episode index: `meta/episodes.jsonl` + `meta/tasks.jsonl` (v2.x), or
//!   `meta/episodes/*/*.parquet` + `meta/tasks.parquet` (v3.0: rows `dataset_from_index..
//!   dataset_to_index`, video times `from_timestamp + timestamp`; the task string in `task` or
//!   in pandas' `__index_level_0__`, as lerobot before 0.5 wrote it);
//! - [`table`]: the Parquet columns (state, action, reward, success, images as PNG);
//! - [`video`]: the cameras' MP4s, AV1 and H.264 decoded in Rust.
//!
//! Opening a dataset reads its metadata only (info.json and the episode index; the data files'
//! success and reward columns where the dataset has those features); an episode's rows are read
//! when a series or frame is first asked for. Cameras are the features of dtype `video` or
//! `image`, whatever their names; state and action are found with or without the
//! `observation.` prefix.
//!
//! Frames are shown as the dataset stores them, row 0 at the top (Origin::Upper). LeRobot's
//! LIBERO datasets hold the simulator's frames rotated 180 degrees (as LeRobot's LIBERO
//! environment wrapper also turns them for its policies); LIBERO's own HDF5 demonstrations
//! hold them upside down and are flipped vertically, so the same scene from the two sources
//! shows mirrored left to right. Each is shown as its policy saw it.

pub mod info;
pub mod table;
pub mod video;

use std::collections::HashMap;
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, MutexGuard};

use ndarray::{Array2, Array3};
use serde_json::{json, Value};

use self::info::{Feature, Info, Storage, Version};
use self::table::Table;
use self::video::{AheadDecoder, VideoIndex};
use super::{
    Camera, Episode, EpisodeError, Frame, Kind, MetaValue, Origin, Precomputed, Series, SeriesInfo,
    Source, StepTensors,
};

/// Whether `dir` is a LeRobot dataset root: it has `meta/info.json`.
pub fn is_dataset(dir: &Path) -> bool {
    dir.join("meta").join("info.json").is_file()
}

/// A camera of the dataset.
#[derive(Debug, Clone)]
struct CameraFeature {
    key: String,
    camera: Camera,
    video: Option<info::VideoInfo>,
}

/// A numeric feature shown as a series.
#[derive(Debug, Clone)]
struct SeriesFeature {
    key: String,
    info: SeriesInfo,
}

/// Where an episode's rows are.
#[derive(Debug, Clone)]
struct DataLoc {
    file: PathBuf,
    /// v3: the global `index` range; v2: `None` (the whole file).
    global: Option<Range<usize>>,
}

/// One episode of the index.
#[derive(Debug, Clone)]
struct EpisodeMeta {
    index: i64,
    tasks: Vec<String>,
    length: usize,
    data: DataLoc,
    /// Per camera (in the dataset's camera order): the MP4 and the episode's start in it.
    videos: Vec<Option<(PathBuf, f64)>>,
}

/// A dataset, shared by its episodes.
#[derive(Debug)]
struct Dataset {
    root: PathBuf,
    info: Info,
    cameras: Vec<CameraFeature>,
    series: Vec<SeriesFeature>,
    episodes: Vec<EpisodeMeta>,
    /// v3: the global index of each data file's first row (the least `dataset_from_index` of
    /// its episodes).
    file_first: HashMap<PathBuf, usize>,
    /// Sample tables of the MP4s, read once, shared by the episodes of a file.
    videos: Mutex<HashMap<PathBuf, Arc<VideoIndex>>>,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    match m.lock() {
        Ok(g) => g,
        Err(p) => p.into_inner(),
    }
}

/// The series name of a feature: `proprio` (observation.state or state), `action`
/// (action or actions), `reward`, `success`, `done`; anything else by its key.
fn series_name(key: &str) -> String {
    let k = key.strip_prefix("observation.").unwrap_or(key);
    match k {
        "state" => "proprio".into(),
        "action" | "actions" => "action".into(),
        "next.reward" | "reward" => "reward".into(),
        "next.success" | "success" | "is_success" => "success".into(),
        "next.done" | "done" => "done".into(),
        _ => key.to_string(),
    }
}

/// A camera's short name: its key less `observation.images.` (or `observation.image.`,
/// `observation.`), where that stays unique.
fn camera_names(keys: &[String]) -> Vec<String> {
    let short: Vec<String> = keys
        .iter()
        .map(|k| {
            ["observation.images.", "observation.image.", "observation."]
                .iter()
                .find_map(|p| k.strip_prefix(p))
                .unwrap_or(k)
                .to_string()
        })
        .collect();
    let unique = (0..short.len()).all(|i| !short[..i].contains(&short[i]));
    if unique {
        short
    } else {
        keys.to_vec()
    }
}

fn jsonl(path: &Path) -> Result<Vec<serde_json::Map<String, Value>>, EpisodeError> {
    let text = std::fs::read_to_string(path).map_err(|e| EpisodeError::io(path, e))?;
    let mut out = Vec::new();
    for (n, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        match serde_json::from_str::<Value>(line) {
            Ok(Value::Object(m)) => out.push(m),
            Ok(other) => {
                return Err(EpisodeError::invalid(
                    path,
                    format!("line {}", n + 1),
                    "a JSON object",
                    other.to_string(),
                ))
            }
            Err(e) => {
                return Err(EpisodeError::invalid(
                    path,
                    format!("line {}", n + 1),
                    "a JSON object",
                    format!("unparsable JSON ({e})"),
                ))
            }
        }
    }
    Ok(out)
}

fn strings_of(v: Option<&Value>) -> Vec<String> {
    match v {
        Some(Value::String(s)) => vec![s.clone()],
        Some(Value::Array(a)) => a
            .iter()
            .filter_map(|x| x.as_str().map(str::to_string))
            .collect(),
        _ => Vec::new(),
    }
}

impl Dataset {
    fn path_of(&self, template: &str, vars: &[(&str, Value)]) -> Result<PathBuf, EpisodeError> {
        let rel = info::fill(template, vars).map_err(|e| {
            EpisodeError::invalid(&self.info.path, "a path template", "LeRobot's fields", e)
        })?;
        Ok(self.root.join(rel))
    }

    /// The v2 episode index: `meta/episodes.jsonl` (and `meta/tasks.jsonl` for episodes
    /// that name no task).
    fn read_v2_episodes(&mut self) -> Result<(), EpisodeError> {
        let meta = self.root.join("meta");
        let eps_path = meta.join("episodes.jsonl");
        let eps = jsonl(&eps_path)?;
        let chunks = self.info.chunks_size as i64;
        let mut out = Vec::with_capacity(eps.len());
        for (n, e) in eps.iter().enumerate() {
            let bad = |what: &str| {
                EpisodeError::invalid(
                    &eps_path,
                    format!("line {}", n + 1),
                    format!("'episode_index' and 'length' ({what})"),
                    Value::Object(e.clone()).to_string(),
                )
            };
            let index = e
                .get("episode_index")
                .and_then(Value::as_i64)
                .ok_or_else(|| bad("no episode_index"))?;
            let length = e
                .get("length")
                .and_then(Value::as_u64)
                .ok_or_else(|| bad("no length"))? as usize;
            let vars = |key: &str| {
                vec![
                    ("episode_chunk", json!(index / chunks)),
                    ("chunk_index", json!(index / chunks)),
                    ("episode_index", json!(index)),
                    ("file_index", json!(index)),
                    ("video_key", json!(key)),
                ]
            };
            let file = self.path_of(&self.info.data_path.clone(), &vars(""))?;
            let mut videos = Vec::new();
            for c in &self.cameras {
                videos.push(match (&c.video, &self.info.video_path) {
                    (Some(_), Some(t)) => Some((self.path_of(t, &vars(&c.key))?, 0.0)),
                    _ => None,
                });
            }
            out.push(EpisodeMeta {
                index,
                tasks: strings_of(e.get("tasks")),
                length,
                data: DataLoc { file, global: None },
                videos,
            });
        }
        self.episodes = out;
        Ok(())
    }

    /// The v3 episode index: every `meta/episodes/chunk-*/file-*.parquet`, in order.
    fn read_v3_episodes(&mut self) -> Result<(), EpisodeError> {
        let dir = self.root.join("meta").join("episodes");
        let mut files = Vec::new();
        let rd = std::fs::read_dir(&dir).map_err(|e| EpisodeError::io(&dir, e))?;
        for chunk in rd.flatten() {
            if chunk.path().is_dir() {
                let rd2 = std::fs::read_dir(chunk.path())
                    .map_err(|e| EpisodeError::io(&chunk.path(), e))?;
                for f in rd2.flatten() {
                    let p = f.path();
                    if p.extension().and_then(|e| e.to_str()) == Some("parquet") {
                        files.push(p);
                    }
                }
            }
        }
        files.sort();
        if files.is_empty() {
            return Err(EpisodeError::missing(
                &dir,
                "the episode index (chunk-*/file-*.parquet)",
            ));
        }
        let tasks = self.read_v3_tasks()?;
        let mut out = Vec::new();
        for f in &files {
            out.extend(self.read_v3_episode_file(f, &tasks)?);
        }
        out.sort_by_key(|e| e.index);
        let mut first: HashMap<PathBuf, usize> = HashMap::new();
        for e in &out {
            if let Some(g) = &e.data.global {
                let v = first.entry(e.data.file.clone()).or_insert(g.start);
                *v = (*v).min(g.start);
            }
        }
        self.file_first = first;
        self.episodes = out;
        Ok(())
    }

    /// `meta/tasks.parquet`: task_index -> task (`task`, or pandas' `__index_level_0__`).
    fn read_v3_tasks(&self) -> Result<HashMap<i64, String>, EpisodeError> {
        let p = self.root.join("meta").join("tasks.parquet");
        if !p.is_file() {
            return Ok(HashMap::new());
        }
        let t = Table::open(&p)?;
        let n = t.num_rows();
        let col = ["task", "__index_level_0__", "tasks"]
            .into_iter()
            .find(|c| t.has(c))
            .ok_or_else(|| {
                EpisodeError::missing(
                    &p,
                    format!(
                        "column 'task' or '__index_level_0__' (the task strings; the file has: {})",
                        t.fields().join(", ")
                    ),
                )
            })?;
        let names = t.read_strings(col, 0..n)?;
        let idx = if t.has("task_index") {
            t.read_i64("task_index", 0..n)?
        } else {
            (0..n as i64).collect()
        };
        Ok(idx
            .into_iter()
            .zip(names)
            .map(|(i, s)| (i, s.into_iter().next().unwrap_or_default()))
            .collect())
    }

    fn read_v3_episode_file(
        &self,
        f: &Path,
        tasks: &HashMap<i64, String>,
    ) -> Result<Vec<EpisodeMeta>, EpisodeError> {
        let t = Table::open(f)?;
        let n = t.num_rows();
        let need = |c: &str| -> Result<Vec<i64>, EpisodeError> { t.read_i64(c, 0..n) };
        let index = need("episode_index")?;
        let from = need("dataset_from_index")?;
        let to = need("dataset_to_index")?;
        let length = if t.has("length") {
            need("length")?
        } else {
            from.iter().zip(&to).map(|(a, b)| b - a).collect()
        };
        let dchunk = need("data/chunk_index")?;
        let dfile = need("data/file_index")?;
        let ep_tasks = if t.has("tasks") {
            t.read_strings("tasks", 0..n)?
        } else {
            vec![Vec::new(); n]
        };
        let mut cams = Vec::new();
        for c in &self.cameras {
            if c.video.is_none() {
                cams.push(None);
                continue;
            }
            let k = &c.key;
            let col = |s: &str| format!("videos/{k}/{s}");
            cams.push(Some((
                need(&col("chunk_index"))?,
                need(&col("file_index"))?,
                t.read_f64(&col("from_timestamp"), 0..n)?.values,
            )));
        }
        let mut out = Vec::with_capacity(n);
        for i in 0..n {
            if from[i] < 0 || to[i] < from[i] || length[i] < 0 {
                return Err(EpisodeError::invalid(
                    f,
                    format!("episode {}", index[i]),
                    "0 <= dataset_from_index <= dataset_to_index",
                    format!("{}..{}", from[i], to[i]),
                ));
            }
            let vars = |key: &str, chunk: i64, file: i64| {
                vec![
                    ("chunk_index", json!(chunk)),
                    ("file_index", json!(file)),
                    ("episode_index", json!(index[i])),
                    ("episode_chunk", json!(chunk)),
                    ("video_key", json!(key)),
                ]
            };
            let file = self.path_of(&self.info.data_path, &vars("", dchunk[i], dfile[i]))?;
            let mut videos = Vec::new();
            for (c, v) in self.cameras.iter().zip(&cams) {
                videos.push(match (v, &self.info.video_path) {
                    (Some((ch, fi, ts)), Some(tpl)) => {
                        Some((self.path_of(tpl, &vars(&c.key, ch[i], fi[i]))?, ts[i]))
                    }
                    _ => None,
                });
            }
            let mut names = ep_tasks[i].clone();
            if names.is_empty() && tasks.len() == 1 {
                names = tasks.values().cloned().collect();
            }
            out.push(EpisodeMeta {
                index: index[i],
                tasks: names,
                length: length[i] as usize,
                data: DataLoc {
                    file,
                    global: Some(from[i] as usize..to[i] as usize),
                },
                videos,
            });
        }
        Ok(out)
    }

    fn video_index(&self, path: &Path) -> Result<Arc<VideoIndex>, EpisodeError> {
        if let Some(v) = lock(&self.videos).get(path) {
            return Ok(v.clone());
        }
        if !path.is_file() {
            return Err(EpisodeError::missing(
                path,
                "the video file (the dataset's video_path names it)",
            ));
        }
        let v = Arc::new(VideoIndex::open(path)?);
        lock(&self.videos).insert(path.to_path_buf(), v.clone());
        Ok(v)
    }
}

/// The rows of one episode, read once.
#[derive(Debug)]
struct Rows {
    /// Seconds from the episode's start, per step.
    timestamps: Vec<f64>,
    /// The rows in the data file.
    rows: Range<usize>,
    /// Per series of the dataset: `[T, width]`.
    series: Vec<Array2<f64>>,
}

#[derive(Debug)]
struct EpisodeSource {
    ds: Arc<Dataset>,
    ep: usize,
    address: String,
    rows: Mutex<Option<Arc<Rows>>>,
    /// Each camera's decoder (video cameras), its thread decoding ahead of the frames read.
    decoders: Vec<Mutex<Option<Arc<AheadDecoder>>>>,
}

impl EpisodeSource {
    fn meta(&self) -> &EpisodeMeta {
        &self.ds.episodes[self.ep]
    }

    /// The rows of the episode in its data file.
    fn locate(&self, t: &Table) -> Result<Range<usize>, EpisodeError> {
        let m = self.meta();
        let n = t.num_rows();
        let Some(g) = &m.data.global else {
            if n < m.length {
                return Err(EpisodeError::invalid(
                    t.path(),
                    "its rows",
                    format!(
                        "{} rows (the episode's length in meta/episodes.jsonl)",
                        m.length
                    ),
                    format!("{n} rows"),
                ));
            }
            return Ok(0..m.length);
        };
        let first = self.ds.file_first.get(&m.data.file).copied().unwrap_or(0);
        let guess = g.start - first..g.end - first;
        // The rows are where the index says when the file's `index` column agrees.
        if guess.end <= n && t.has("index") && !guess.is_empty() {
            let a = t.read_i64("index", guess.start..guess.start + 1)?;
            let b = t.read_i64("index", guess.end - 1..guess.end)?;
            if a[0] as usize == g.start && b[0] as usize == g.end - 1 {
                return Ok(guess);
            }
        }
        // Else scan the episode_index column.
        let e = t.read_i64("episode_index", 0..n)?;
        let mut rows = (0..n).filter(|&r| e[r] == m.index);
        let a = rows.next().ok_or_else(|| {
            EpisodeError::invalid(
                t.path(),
                "column 'episode_index'",
                format!("the rows of episode {}", m.index),
                "none",
            )
        })?;
        let b = rows.next_back().unwrap_or(a) + 1;
        Ok(a..b)
    }

    fn rows(&self) -> Result<Arc<Rows>, EpisodeError> {
        if let Some(r) = lock(&self.rows).as_ref() {
            return Ok(r.clone());
        }
        let m = self.meta();
        let file = &m.data.file;
        if !file.is_file() {
            return Err(EpisodeError::missing(
                file,
                "the episode's data file (the dataset's data_path names it)",
            ));
        }
        let t = Table::open(file)?;
        let rows = self.locate(&t)?;
        let fps = self.ds.info.fps;
        let timestamps = if t.has("timestamp") {
            t.read_f64("timestamp", rows.clone())?.values
        } else if t.has("frame_index") {
            t.read_f64("frame_index", rows.clone())?
                .values
                .iter()
                .map(|f| f / fps)
                .collect()
        } else {
            (0..rows.len()).map(|i| i as f64 / fps).collect()
        };
        let mut series = Vec::new();
        for s in &self.ds.series {
            let c = t.read_f64(&s.key, rows.clone())?;
            let w = s.info.width;
            if let Some((r, &l)) = c.lengths.iter().enumerate().find(|(_, &l)| l != w) {
                return Err(EpisodeError::invalid(
                    file,
                    format!("column '{}' at row {}", s.key, rows.start + r),
                    format!("{w} values (its shape in meta/info.json)"),
                    format!("{l}"),
                ));
            }
            series.push(
                Array2::from_shape_vec((rows.len(), w), c.values)
                    .map_err(|e| EpisodeError::invalid(file, &s.key, "[T, D]", e.to_string()))?,
            );
        }
        if timestamps.len() != m.length {
            return Err(EpisodeError::invalid(
                file,
                format!("the rows of episode {}", m.index),
                format!(
                    "{} rows (the episode's length in the episode index)",
                    m.length
                ),
                format!("{}", timestamps.len()),
            ));
        }
        let r = Arc::new(Rows {
            timestamps,
            rows,
            series,
        });
        *lock(&self.rows) = Some(r.clone());
        Ok(r)
    }

    fn camera(&self, name: &str) -> Result<usize, EpisodeError> {
        self.ds
            .cameras
            .iter()
            .position(|c| c.camera.name == name)
            .ok_or_else(|| {
                EpisodeError::not_found(
                    self.address.clone(),
                    "camera",
                    name,
                    self.ds
                        .cameras
                        .iter()
                        .map(|c| c.camera.name.clone())
                        .collect(),
                )
            })
    }

    fn image_frame(&self, ci: usize, step: usize) -> Result<Array3<u8>, EpisodeError> {
        let c = &self.ds.cameras[ci];
        let rows = self.rows()?;
        let file = &self.meta().data.file;
        let t = Table::open(file)?;
        let r = rows.rows.start + step;
        let col = t.read_binary(&c.key, Some("bytes"), r..r + 1)?;
        let bytes = match col.values.into_iter().next().flatten() {
            Some(b) if !b.is_empty() => b,
            _ => {
                // The Image struct may hold a path instead of the bytes.
                let path = t
                    .read_binary(&c.key, Some("path"), r..r + 1)
                    .ok()
                    .and_then(|c| c.values.into_iter().next().flatten())
                    .map(|b| String::from_utf8_lossy(&b).into_owned());
                match path {
                    Some(p) if !p.is_empty() => {
                        let full = self.ds.root.join(&p);
                        std::fs::read(&full).map_err(|e| EpisodeError::io(&full, e))?
                    }
                    _ => {
                        return Err(EpisodeError::invalid(
                            file,
                            format!("column '{}' at row {r}", c.key),
                            "an image (PNG bytes)",
                            "neither bytes nor a path",
                        ))
                    }
                }
            }
        };
        let img = image::load_from_memory(&bytes).map_err(|e| {
            EpisodeError::invalid(
                file,
                format!("column '{}' at row {r}", c.key),
                "an image (PNG bytes)",
                e.to_string(),
            )
        })?;
        let rgb = img.to_rgb8();
        let (w, h) = (rgb.width() as usize, rgb.height() as usize);
        Array3::from_shape_vec((h, w, 3), rgb.into_raw())
            .map_err(|e| EpisodeError::invalid(file, &c.key, "[H, W, 3]", e.to_string()))
    }

    fn video_frame(&self, ci: usize, step: usize) -> Result<Array3<u8>, EpisodeError> {
        let c = &self.ds.cameras[ci];
        let (path, from) = self.meta().videos[ci].clone().ok_or_else(|| {
            EpisodeError::missing(
                &self.ds.info.path,
                format!("'video_path' (camera '{}' is a video)", c.camera.name),
            )
        })?;
        if let Some(v) = &c.video {
            if v.is_depth_map {
                return Err(video::unsupported(
                    &path,
                    &format!(
                        "a depth map ({})",
                        v.codec.clone().unwrap_or_else(|| "hevc".into())
                    ),
                ));
            }
        }
        let rows = self.rows()?;
        let first = self.decoders.iter().all(|d| lock(d).is_none());
        let d = self.decoder(ci, &path)?;
        let k = d.index.frame_at(from + rows.timestamps[step])?;
        // The other cameras start on the same step (each on its thread) while this one
        // decodes: the app asks for every camera's frame of a step. At the first frame read
        // all of them start; after it, those read before.
        for (oi, other) in self.ds.cameras.iter().enumerate() {
            if oi == ci || other.video.as_ref().is_none_or(|v| v.is_depth_map) {
                continue;
            }
            let Some((op, of)) = self.meta().videos.get(oi).cloned().flatten() else {
                continue;
            };
            let started = lock(&self.decoders[oi]).clone();
            let dec = match started {
                Some(d) if d.index.path == op => Some(d),
                Some(_) => self.decoder(oi, &op).ok(),
                None if first => self.decoder(oi, &op).ok(),
                None => None,
            };
            if let Some(dec) = dec {
                if let Ok(k) = dec.index.frame_at(of + rows.timestamps[step]) {
                    dec.hint(k);
                }
            }
        }
        d.frame(k)
    }

    /// Camera `ci`'s decoder of the video at `path`, started where it is not.
    fn decoder(&self, ci: usize, path: &Path) -> Result<Arc<AheadDecoder>, EpisodeError> {
        let mut dec = lock(&self.decoders[ci]);
        match dec.as_ref() {
            Some(d) if d.index.path == path => Ok(d.clone()),
            _ => {
                let index = self.ds.video_index(path)?;
                let d = Arc::new(AheadDecoder::new(index)?);
                *dec = Some(d.clone());
                Ok(d)
            }
        }
    }
}

impl Source for EpisodeSource {
    fn read_step(&self, _step: usize, _target: Option<&str>) -> Result<StepTensors, EpisodeError> {
        Err(EpisodeError::BadAddress {
            address: self.address.clone(),
            reason: "a LeRobot dataset episode has no attention".into(),
        })
    }

    fn close(&self) {
        *lock(&self.rows) = None;
        for d in &self.decoders {
            *lock(d) = None;
        }
    }

    fn read_frame(&self, camera: &str, step: usize) -> Result<Frame, EpisodeError> {
        let ci = self.camera(camera)?;
        let pixels = if self.ds.cameras[ci].video.is_some() {
            self.video_frame(ci, step)?
        } else {
            self.image_frame(ci, step)?
        };
        Ok(Frame {
            camera: camera.to_string(),
            step,
            pixels,
        })
    }

    fn read_series(&self, name: &str) -> Result<Series, EpisodeError> {
        let i = self
            .ds
            .series
            .iter()
            .position(|s| s.info.name == name)
            .ok_or_else(|| {
                EpisodeError::not_found(
                    self.address.clone(),
                    "series",
                    name,
                    self.ds.series.iter().map(|s| s.info.name.clone()).collect(),
                )
            })?;
        let rows = self.rows()?;
        Ok(Series {
            info: self.ds.series[i].info.clone(),
            data: rows.series[i].clone(),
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

/// The bytes of the dataset's files (meta, data, videos).
fn dataset_bytes(root: &Path) -> u64 {
    let mut total = 0;
    let mut stack: Vec<PathBuf> = ["meta", "data", "videos"]
        .iter()
        .map(|d| root.join(d))
        .collect();
    while let Some(d) = stack.pop() {
        let Ok(rd) = std::fs::read_dir(&d) else {
            continue;
        };
        for e in rd.flatten() {
            match e.file_type() {
                Ok(t) if t.is_dir() => stack.push(e.path()),
                Ok(t) if t.is_file() => total += e.metadata().map(|m| m.len()).unwrap_or(0),
                _ => {}
            }
        }
    }
    total
}

/// Per episode: (success after each step, the sum of its rewards), where the dataset has a
/// success or reward feature: those columns of the data files, read in parallel.
#[allow(clippy::type_complexity)]
fn outcomes(ds: &Dataset) -> Result<Vec<(Option<Vec<bool>>, Option<f64>)>, EpisodeError> {
    let find = |name: &str| ds.series.iter().find(|s| s.info.name == name);
    let (succ, rew) = (find("success"), find("reward"));
    if succ.is_none() && rew.is_none() {
        return Ok(vec![(None, None); ds.episodes.len()]);
    }
    // One read per data file: its rows for every episode in it.
    let mut files: Vec<PathBuf> = ds.episodes.iter().map(|e| e.data.file.clone()).collect();
    files.sort();
    files.dedup();
    let read = |f: &PathBuf| -> Result<(Vec<f64>, Vec<f64>, Vec<i64>), EpisodeError> {
        let t = Table::open(f)?;
        let n = t.num_rows();
        let col = |s: Option<&SeriesFeature>| -> Result<Vec<f64>, EpisodeError> {
            match s {
                Some(s) => Ok(t.read_f64(&s.key, 0..n)?.values),
                None => Ok(Vec::new()),
            }
        };
        let e = if ds.info.version == Version::V30 {
            t.read_i64("episode_index", 0..n)?
        } else {
            Vec::new()
        };
        Ok((col(succ)?, col(rew)?, e))
    };
    let cols = crate::par::map(&files, crate::par::threads(), read);
    let mut by_file: HashMap<&PathBuf, (Vec<f64>, Vec<f64>, Vec<i64>)> = HashMap::new();
    for (f, c) in files.iter().zip(cols) {
        by_file.insert(f, c?);
    }
    let mut out = Vec::with_capacity(ds.episodes.len());
    for e in &ds.episodes {
        let (s, r, idx) = &by_file[&e.data.file];
        let rows: Vec<usize> = if ds.info.version == Version::V30 {
            (0..idx.len()).filter(|&i| idx[i] == e.index).collect()
        } else {
            (0..e.length.min(s.len().max(r.len()))).collect()
        };
        let success = succ.map(|_| {
            rows.iter()
                .map(|&i| s[i] != 0.0 && s[i].is_finite())
                .collect()
        });
        let reward = rew.map(|_| rows.iter().map(|&i| r[i]).filter(|x| x.is_finite()).sum());
        out.push((success, reward));
    }
    Ok(out)
}

/// Opens every episode of the dataset at `root`, or the one `fragment` names
/// (`episode_<i>`).
pub fn open(root: &Path, fragment: Option<&str>) -> Result<Vec<Episode>, EpisodeError> {
    let info = info::read(root)?;
    let cam_feats: Vec<&Feature> = info
        .features
        .iter()
        .filter(|f| matches!(f.storage, Storage::Video(_) | Storage::Image))
        .collect();
    let names = camera_names(&cam_feats.iter().map(|f| f.key.clone()).collect::<Vec<_>>());
    let cameras: Vec<CameraFeature> = cam_feats
        .iter()
        .zip(names)
        .map(|(f, name)| {
            let video = match &f.storage {
                Storage::Video(v) => Some(v.clone()),
                _ => None,
            };
            // LeRobot's shape is [H, W, C] (older files: [C, H, W]).
            let (mut h, mut w, mut c) = match f.shape.as_slice() {
                [h, w, c] if *c <= 4 => (*h, *w, *c),
                [c, h, w] if *c <= 4 => (*h, *w, *c),
                [h, w] => (*h, *w, 1),
                _ => (0, 0, 3),
            };
            if let Some(v) = &video {
                h = v.height.unwrap_or(h);
                w = v.width.unwrap_or(w);
            }
            if c != 1 {
                c = 3;
            }
            CameraFeature {
                key: f.key.clone(),
                camera: Camera {
                    name,
                    height: h,
                    width: w,
                    channels: c,
                    origin: Origin::Upper,
                },
                video,
            }
        })
        .collect();
    let mut series = Vec::new();
    for f in &info.features {
        if f.storage != Storage::Numeric || info::DEFAULT_COLUMNS.contains(&f.key.as_str()) {
            continue;
        }
        let name = series_name(&f.key);
        if series.iter().any(|s: &SeriesFeature| s.info.name == name) {
            continue;
        }
        let w = f.width();
        let columns = f.names.clone().unwrap_or_else(|| {
            if w == 1 {
                vec![name.clone()]
            } else {
                (0..w).map(|i| format!("{name}[{i}]")).collect()
            }
        });
        series.push(SeriesFeature {
            key: f.key.clone(),
            info: SeriesInfo::plain(name, columns),
        });
    }
    // The file's order is lost (serde_json sorts keys): the known series first, as the other
    // sources list them.
    let rank = |n: &str| {
        ["proprio", "action", "reward", "success", "done"]
            .iter()
            .position(|k| *k == n)
            .unwrap_or(usize::MAX)
    };
    series.sort_by_key(|s: &SeriesFeature| rank(&s.info.name));
    let mut ds = Dataset {
        root: root.to_path_buf(),
        info,
        cameras,
        series,
        episodes: Vec::new(),
        file_first: HashMap::new(),
        videos: Mutex::new(HashMap::new()),
    };
    match ds.info.version {
        Version::V20 | Version::V21 => ds.read_v2_episodes()?,
        Version::V30 => ds.read_v3_episodes()?,
    }
    let want: Option<i64> = match fragment {
        None => None,
        Some(f) => Some(
            f.strip_prefix("episode_")
                .and_then(|n| n.parse().ok())
                .ok_or_else(|| EpisodeError::BadAddress {
                    address: format!("{}#{f}", root.display()),
                    reason: "a LeRobot dataset's episodes are #episode_<i>".into(),
                })?,
        ),
    };
    if let Some(w) = want {
        if !ds.episodes.iter().any(|e| e.index == w) {
            let valid: Vec<String> = ds
                .episodes
                .iter()
                .take(20)
                .map(|e| format!("episode_{}", e.index))
                .collect();
            return Err(EpisodeError::not_found(
                root.display().to_string(),
                "episode",
                &format!("episode_{w}"),
                valid,
            ));
        }
        ds.episodes.retain(|e| e.index == w);
    }
    let outcomes = outcomes(&ds)?;
    let ds = Arc::new(ds);
    let file_size = dataset_bytes(root);
    let name = root
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| root.display().to_string());
    let videos: Vec<String> = ds
        .cameras
        .iter()
        .map(|c| {
            let how = match &c.video {
                Some(v) => v.codec.clone().unwrap_or_else(|| "video".into()),
                None => "png in parquet".into(),
            };
            format!(
                "{} {}x{} {how}",
                c.camera.name, c.camera.width, c.camera.height
            )
        })
        .collect();
    let mut eps = Vec::with_capacity(ds.episodes.len());
    for (i, (m, (success, reward))) in ds.episodes.iter().zip(outcomes).enumerate() {
        let address = format!("{}#episode_{}", root.display(), m.index);
        let mut meta = Vec::new();
        if let Some(t) = m.tasks.first() {
            meta.push(("task_name".to_string(), MetaValue::Str(t.clone())));
            meta.push((
                "language_instruction".to_string(),
                MetaValue::Str(t.clone()),
            ));
        }
        if m.tasks.len() > 1 {
            meta.push(("tasks".into(), MetaValue::Str(m.tasks.join(" | "))));
        }
        meta.push(("episode_index".into(), MetaValue::Int(m.index)));
        meta.push(("dataset".into(), MetaValue::Str(name.clone())));
        meta.push((
            "codebase_version".into(),
            MetaValue::Str(ds.info.version_text.clone()),
        ));
        if let Some(r) = &ds.info.robot_type {
            meta.push(("robot_type".into(), MetaValue::Str(r.clone())));
        }
        meta.push(("fps".into(), MetaValue::Float(ds.info.fps)));
        if let Some(r) = reward {
            meta.push(("reward".into(), MetaValue::Float(r)));
        }
        if !videos.is_empty() {
            meta.push(("cameras".into(), MetaValue::Str(videos.join(", "))));
        }
        let source = EpisodeSource {
            ds: ds.clone(),
            ep: i,
            address: address.clone(),
            rows: Mutex::new(None),
            decoders: ds.cameras.iter().map(|_| Mutex::new(None)).collect(),
        };
        eps.push(Episode {
            path: root.to_path_buf(),
            address,
            kind: Kind::LerobotEpisode,
            file_size,
            meta,
            tokens: None,
            decoder_tokens: None,
            layout: None,
            targets: Vec::new(),
            steps: m.length,
            t: (0..m.length as i64).collect(),
            n_tokens: None,
            token_mask: None,
            series: ds.series.iter().map(|s| s.info.clone()).collect(),
            cameras: ds.cameras.iter().map(|c| c.camera.clone()).collect(),
            precomputed: Vec::new(),
            spatial: Vec::new(),
            faithfulness: None,
            film: Vec::new(),
            reduced: None,
            kept: None,
            layer_tokens: None,
            attributions: Vec::new(),
            success: success.filter(|s| s.len() == m.length),
            incomplete: None,
            source: Arc::new(source),
        });
    }
    Ok(eps)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cameras_are_named_short_where_unique() {
        let keys = vec![
            "observation.images.image".to_string(),
            "observation.images.wrist_image".to_string(),
        ];
        assert_eq!(camera_names(&keys), ["image", "wrist_image"]);
        let clash = vec![
            "observation.images.top".to_string(),
            "observation.top".to_string(),
        ];
        assert_eq!(camera_names(&clash), clash);
    }

    #[test]
    fn state_and_action_with_or_without_the_prefix() {
        assert_eq!(series_name("observation.state"), "proprio");
        assert_eq!(series_name("state"), "proprio");
        assert_eq!(series_name("actions"), "action");
        assert_eq!(series_name("next.reward"), "reward");
        assert_eq!(
            series_name("observation.states.ee_state"),
            "observation.states.ee_state"
        );
    }
}
