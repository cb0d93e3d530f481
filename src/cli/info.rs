//! `attnscope info`.

use attnscope::episode::catalog;
use attnscope::report::info::{listing, EpisodeInfo, InfoEntry};

use super::args::InfoArgs;
use super::{out, warn, Failure};

pub fn run(a: &InfoArgs) -> Result<u8, Failure> {
    let entries = catalog::expand(&a.paths);
    let mut infos: Vec<EpisodeInfo> = Vec::new();
    let mut listed: Vec<InfoEntry> = Vec::new();
    let mut errors: Vec<String> = Vec::new();
    for e in &entries {
        match &e.result {
            Ok(eps) => {
                for ep in eps {
                    let info = EpisodeInfo::new(ep);
                    listed.push(InfoEntry::Episode(Box::new(info.clone())));
                    infos.push(info);
                }
            }
            Err(err) => {
                listed.push(InfoEntry::Error {
                    path: e.path.display().to_string(),
                    error: err.to_string(),
                });
                errors.push(err.to_string());
            }
        }
    }
    let any_dir = a.paths.iter().any(|p| std::path::Path::new(p).is_dir());
    if a.json {
        out(&(serde_json::to_string_pretty(&listed).unwrap_or_default() + "\n"));
    } else if infos.len() == 1 && !any_dir {
        out(&infos[0].block());
    } else if !infos.is_empty() || any_dir {
        let files = entries.iter().filter(|e| e.result.is_ok()).count();
        let bytes: u64 = entries
            .iter()
            .filter_map(|e| e.result.as_ref().ok().and_then(|v| v.first()))
            .map(|e| e.file_size)
            .sum();
        out(&listing(&infos, files, bytes, errors.len()));
    }
    for e in &errors {
        warn(e);
    }
    Ok(if errors.is_empty() { 0 } else { 1 })
}
