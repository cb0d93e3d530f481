//! `meta/info.json`, read as tolerantly as LeRobot reads it: `fps` an int or a float, every
//! form of `names`, a video's `info` (or `video_info`, or `meta`), unknown keys ignored.

use std::path::{Path, PathBuf};

use serde_json::Value;

use crate::episode::EpisodeError;

/// The layouts attnscope reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Version {
    /// One Parquet file and one MP4 per camera per episode; `meta/episodes.jsonl`.
    V20,
    /// v2.0 with `meta/episodes_stats.jsonl`.
    V21,
    /// Many episodes per file (`meta/episodes/*.parquet`, row and time ranges).
    V30,
}

impl Version {
    pub fn as_str(self) -> &'static str {
        match self {
            Version::V20 => "v2.0",
            Version::V21 => "v2.1",
            Version::V30 => "v3.0",
        }
    }
    pub fn is_v2(self) -> bool {
        matches!(self, Version::V20 | Version::V21)
    }
}

/// What a feature holds.
#[derive(Debug, Clone, PartialEq)]
pub enum Storage {
    /// An MP4 per camera (no Parquet column).
    Video(VideoInfo),
    /// PNG (or another image) bytes inside the Parquet (the Hugging Face Image struct).
    Image,
    /// Numbers or booleans: a scalar or a fixed-size list column.
    Numeric,
    /// Strings, language structs and anything else attnscope does not show.
    Other,
}

/// The `info` of a video feature.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct VideoInfo {
    pub codec: Option<String>,
    pub pix_fmt: Option<String>,
    pub height: Option<usize>,
    pub width: Option<usize>,
    pub fps: Option<f64>,
    pub is_depth_map: bool,
}

/// One entry of `features`.
#[derive(Debug, Clone, PartialEq)]
pub struct Feature {
    pub key: String,
    pub dtype: String,
    pub shape: Vec<usize>,
    /// The names, flattened (`None` where the file has none that fit the shape).
    pub names: Option<Vec<String>>,
    pub storage: Storage,
}

impl Feature {
    /// Values per row (the product of the shape, 1 for a scalar).
    pub fn width(&self) -> usize {
        self.shape.iter().product::<usize>().max(1)
    }
}

/// `meta/info.json`.
#[derive(Debug, Clone, PartialEq)]
pub struct Info {
    pub path: PathBuf,
    pub version: Version,
    /// The version as the file writes it (`v2.1`).
    pub version_text: String,
    pub robot_type: Option<String>,
    pub fps: f64,
    pub total_episodes: Option<usize>,
    pub total_frames: Option<usize>,
    pub chunks_size: usize,
    pub data_path: String,
    pub video_path: Option<String>,
    /// In the file's order.
    pub features: Vec<Feature>,
}

/// The columns every LeRobot dataset has; not series.
pub const DEFAULT_COLUMNS: [&str; 5] = [
    "timestamp",
    "frame_index",
    "episode_index",
    "index",
    "task_index",
];

fn as_usize(v: &Value) -> Option<usize> {
    v.as_u64().map(|x| x as usize).or_else(|| {
        v.as_f64()
            .filter(|x| *x >= 0.0 && x.fract() == 0.0)
            .map(|x| x as usize)
    })
}

/// `names` in any of its forms, flattened: `["x", "y"]`, `[["m1", "m2"]]`, `{"motors": [...]}`,
/// `{"axes": [...]}`, a single string (`"x,y,z"` split at commas), or `null`.
pub fn flatten_names(v: &Value) -> Vec<String> {
    match v {
        Value::Null => Vec::new(),
        Value::String(s) => s
            .split(',')
            .map(|p| p.trim().to_string())
            .filter(|p| !p.is_empty())
            .collect(),
        Value::Array(items) => items
            .iter()
            .flat_map(|i| match i {
                Value::String(s) => vec![s.clone()],
                other => flatten_names(other),
            })
            .collect(),
        Value::Object(m) => m.values().flat_map(flatten_names).collect(),
        Value::Number(n) => vec![n.to_string()],
        Value::Bool(b) => vec![b.to_string()],
    }
}

fn video_info(f: &serde_json::Map<String, Value>) -> VideoInfo {
    let info = ["info", "video_info", "meta"]
        .iter()
        .find_map(|k| f.get(*k).and_then(Value::as_object));
    let Some(info) = info else {
        return VideoInfo::default();
    };
    let get = |k: &str| {
        info.get(k)
            .or_else(|| info.get(&format!("video.{k}")))
            .or_else(|| info.get(k.trim_start_matches("video.")))
    };
    VideoInfo {
        codec: get("video.codec")
            .and_then(Value::as_str)
            .map(str::to_string),
        pix_fmt: get("video.pix_fmt")
            .and_then(Value::as_str)
            .map(str::to_string),
        height: get("video.height").and_then(as_usize),
        width: get("video.width").and_then(as_usize),
        fps: get("video.fps").and_then(Value::as_f64),
        is_depth_map: get("video.is_depth_map")
            .and_then(Value::as_bool)
            .unwrap_or(false),
    }
}

/// The codebase versions attnscope reads, for messages.
pub const KNOWN: &str = "v2.0, v2.1 or v3.0";

/// Parses `meta/info.json` of the dataset at `root`.
pub fn read(root: &Path) -> Result<Info, EpisodeError> {
    let path = root.join("meta").join("info.json");
    let text = std::fs::read_to_string(&path).map_err(|e| EpisodeError::io(&path, e))?;
    parse(&path, &text, root)
}

/// Parses the text of an `info.json` (`root`: the dataset, to tell the version from its
/// folders where the file does not say it).
pub fn parse(path: &Path, text: &str, root: &Path) -> Result<Info, EpisodeError> {
    let v: Value = serde_json::from_str(text).map_err(|e| {
        EpisodeError::invalid(path, "meta/info.json", "JSON", format!("unparsable ({e})"))
    })?;
    let obj = v.as_object().ok_or_else(|| {
        EpisodeError::invalid(path, "meta/info.json", "a JSON object", v.to_string())
    })?;
    let version_text = obj
        .get("codebase_version")
        .and_then(Value::as_str)
        .map(str::to_string);
    let version = match version_text.as_deref().map(|s| s.trim_start_matches('v')) {
        Some("2.0") => Version::V20,
        Some("2.1") => Version::V21,
        Some("3.0") => Version::V30,
        Some(other) => {
            return Err(EpisodeError::invalid(
                path,
                "'codebase_version'",
                format!("a LeRobot dataset version attnscope reads ({KNOWN})"),
                format!(
                    "\"{}\"{}",
                    version_text.clone().unwrap_or_default(),
                    if other.starts_with('1') {
                        " (convert it with LeRobot's converters first)"
                    } else {
                        ""
                    }
                ),
            ))
        }
        // No version: the folders say (meta/episodes/ is v3; meta/episodes.jsonl is v2).
        None => {
            if root.join("meta").join("episodes").is_dir() {
                Version::V30
            } else if root.join("meta").join("episodes_stats.jsonl").is_file() {
                Version::V21
            } else if root.join("meta").join("episodes.jsonl").is_file() {
                Version::V20
            } else {
                return Err(EpisodeError::missing(
                    path,
                    format!(
                        "'codebase_version' ({KNOWN}), and neither meta/episodes/ nor \
                         meta/episodes.jsonl beside it says the layout"
                    ),
                ));
            }
        }
    };
    let fps = obj.get("fps").and_then(Value::as_f64).ok_or_else(|| {
        EpisodeError::invalid(
            path,
            "'fps'",
            "a number",
            obj.get("fps")
                .map(|f| f.to_string())
                .unwrap_or_else(|| "nothing".into()),
        )
    })?;
    if !(fps.is_finite() && fps > 0.0) {
        return Err(EpisodeError::invalid(
            path,
            "'fps'",
            "a positive number",
            fps.to_string(),
        ));
    }
    let default_data = match version {
        Version::V30 => "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        _ => "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
    };
    let data_path = obj
        .get("data_path")
        .and_then(Value::as_str)
        .unwrap_or(default_data)
        .to_string();
    let video_path = obj
        .get("video_path")
        .and_then(Value::as_str)
        .map(str::to_string);
    let features_v = obj
        .get("features")
        .and_then(Value::as_object)
        .ok_or_else(|| EpisodeError::missing(path, "'features' (an object of features)"))?;
    let mut features = Vec::new();
    for (key, f) in features_v {
        // Not a feature (LeRobot ignores what it does not know; so does attnscope).
        let Some(f) = f.as_object() else {
            continue;
        };
        let dtype = f
            .get("dtype")
            .and_then(Value::as_str)
            .unwrap_or("")
            .to_string();
        let shape: Vec<usize> = f
            .get("shape")
            .and_then(Value::as_array)
            .map(|a| a.iter().filter_map(as_usize).collect())
            .unwrap_or_default();
        let storage = match dtype.as_str() {
            "video" => Storage::Video(video_info(f)),
            "image" => Storage::Image,
            "float16" | "float32" | "float64" | "int8" | "int16" | "int32" | "int64" | "uint8"
            | "uint16" | "uint32" | "uint64" | "bool" => Storage::Numeric,
            _ => Storage::Other,
        };
        let mut feature = Feature {
            key: key.clone(),
            dtype,
            shape,
            names: None,
            storage,
        };
        let names = f.get("names").map(flatten_names).unwrap_or_default();
        if feature.storage == Storage::Numeric && names.len() == feature.width() {
            feature.names = Some(names);
        }
        features.push(feature);
    }
    Ok(Info {
        path: path.to_path_buf(),
        version,
        version_text: version_text.unwrap_or_else(|| version.as_str().to_string()),
        robot_type: obj
            .get("robot_type")
            .and_then(Value::as_str)
            .map(str::to_string),
        fps,
        total_episodes: obj.get("total_episodes").and_then(as_usize),
        total_frames: obj.get("total_frames").and_then(as_usize),
        chunks_size: obj
            .get("chunks_size")
            .and_then(as_usize)
            .filter(|&c| c > 0)
            .unwrap_or(1000),
        data_path,
        video_path,
        features,
    })
}

/// A path template as LeRobot writes them (Python's `str.format`: `{name}`, `{name:03d}`),
/// filled in from `vars`. An unknown name is an error naming the template.
pub fn fill(template: &str, vars: &[(&str, Value)]) -> Result<String, String> {
    let mut out = String::new();
    let mut rest = template;
    while let Some(i) = rest.find('{') {
        out.push_str(&rest[..i]);
        let after = &rest[i + 1..];
        let j = after
            .find('}')
            .ok_or_else(|| format!("an unclosed '{{' in {template:?}"))?;
        let spec = &after[..j];
        let (name, fmt) = spec.split_once(':').unwrap_or((spec, ""));
        let value = vars
            .iter()
            .find(|(n, _)| *n == name)
            .map(|(_, v)| v)
            .ok_or_else(|| format!("{{{name}}} in {template:?} is not a field attnscope knows"))?;
        match value {
            Value::String(s) => out.push_str(s),
            Value::Number(n) => {
                let n = n.as_i64().unwrap_or(0);
                let width: usize = fmt
                    .trim_end_matches('d')
                    .trim_start_matches('0')
                    .parse()
                    .unwrap_or(0);
                out.push_str(&format!("{n:0width$}"));
            }
            other => out.push_str(&other.to_string()),
        }
        rest = &after[j + 1..];
    }
    out.push_str(rest);
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn names_in_every_form_flatten() {
        assert_eq!(flatten_names(&json!(null)), Vec::<String>::new());
        assert_eq!(flatten_names(&json!(["x", "y"])), ["x", "y"]);
        assert_eq!(flatten_names(&json!([["m1", "m2"]])), ["m1", "m2"]);
        assert_eq!(flatten_names(&json!({"motors": ["a", "b"]})), ["a", "b"]);
        assert_eq!(
            flatten_names(&json!({"axes": ["x", "y", "z"]})),
            ["x", "y", "z"]
        );
        assert_eq!(flatten_names(&json!("x, y,z")), ["x", "y", "z"]);
    }

    #[test]
    fn templates_fill_as_python_formats_them() {
        let t = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4";
        let got = fill(
            t,
            &[
                ("episode_chunk", json!(1)),
                ("video_key", json!("observation.images.image")),
                ("episode_index", json!(1042)),
            ],
        )
        .unwrap();
        assert_eq!(
            got,
            "videos/chunk-001/observation.images.image/episode_001042.mp4"
        );
        assert!(fill("data/{nope}.parquet", &[])
            .unwrap_err()
            .contains("{nope}"));
    }

    #[test]
    fn fps_as_float_and_an_unknown_version() {
        let root = Path::new("/nonexistent");
        let p = Path::new("/nonexistent/meta/info.json");
        let ok = parse(
            p,
            r#"{"codebase_version": "v2.1", "fps": 10.0, "features": {
                "observation.state": {"dtype": "float32", "shape": [2], "names": {"motors": ["a", "b"]}},
                "observation.images.image": {"dtype": "video", "shape": [4, 4, 3], "names": null,
                    "video_info": {"video.codec": "av1", "video.fps": 10}},
                "extra": 3, "tools": []}, "unknown_key": 1}"#,
            root,
        );
        let info = ok.unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(info.fps, 10.0);
        assert_eq!(info.version, Version::V21);
        let state = &info
            .features
            .iter()
            .find(|f| f.key == "observation.state")
            .unwrap();
        assert_eq!(
            state.names.as_deref(),
            Some(&["a".to_string(), "b".to_string()][..])
        );
        let cam = info
            .features
            .iter()
            .find(|f| f.key == "observation.images.image")
            .unwrap();
        match &cam.storage {
            Storage::Video(v) => assert_eq!(v.codec.as_deref(), Some("av1")),
            other => panic!("{other:?}"),
        }
        let e = parse(
            p,
            r#"{"codebase_version": "v4.0", "fps": 10, "features": {}}"#,
            root,
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("info.json") && e.contains("v4.0") && e.contains("v2.0"),
            "{e}"
        );
    }
}
