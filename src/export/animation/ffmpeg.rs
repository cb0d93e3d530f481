//! The MP4 writer: an `ffmpeg` found on `PATH`, the frames piped to it as raw RGB.

use std::io::Write;
use std::path::{Path, PathBuf};

use crate::analysis::request::RequestError;

use super::super::ExportError;
use super::{write_err, FrameSink};

/// The `ffmpeg` on `PATH` (`ATTNSCOPE_FFMPEG` names another), if there is one.
pub fn find_ffmpeg() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("ATTNSCOPE_FFMPEG") {
        let p = PathBuf::from(p);
        return p.is_file().then_some(p);
    }
    let path = std::env::var_os("PATH")?;
    std::env::split_paths(&path)
        .map(|d| d.join("ffmpeg"))
        .find(|p| is_executable(p))
}

fn is_executable(p: &Path) -> bool {
    use std::os::unix::fs::PermissionsExt;
    std::fs::metadata(p).is_ok_and(|m| m.is_file() && m.permissions().mode() & 0o111 != 0)
}

/// What is said where `--format mp4` finds no `ffmpeg` ([`RequestError::NoFfmpeg`]).
pub fn no_ffmpeg() -> String {
    RequestError::NoFfmpeg.to_string()
}

/// An `ffmpeg` reading raw RGB frames on its standard input.
pub(super) struct Mp4Sink {
    path: PathBuf,
    child: std::process::Child,
    stdin: Option<std::process::ChildStdin>,
    stderr: Option<std::thread::JoinHandle<String>>,
}

impl Mp4Sink {
    pub(super) fn start(
        bin: &Path,
        path: &Path,
        w: u32,
        h: u32,
        fps: u32,
    ) -> Result<Mp4Sink, ExportError> {
        use std::process::{Command, Stdio};
        let mut child = Command::new(bin)
            .args(["-hide_banner", "-loglevel", "error", "-y"])
            .args(["-f", "rawvideo", "-pix_fmt", "rgb24"])
            .args(["-s", &format!("{w}x{h}")])
            .args(["-framerate", &fps.to_string()])
            .args(["-i", "-"])
            .args(["-pix_fmt", "yuv420p", "-movflags", "+faststart"])
            .arg(path)
            .stdin(Stdio::piped())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|e| ExportError::Write {
                path: path.to_path_buf(),
                message: format!("cannot start {}: {e}", bin.display()),
            })?;
        let stdin = child.stdin.take();
        let stderr = child.stderr.take().map(|mut s| {
            std::thread::spawn(move || {
                let mut text = String::new();
                let _ = std::io::Read::read_to_string(&mut s, &mut text);
                text
            })
        });
        Ok(Mp4Sink {
            path: path.to_path_buf(),
            child,
            stdin,
            stderr,
        })
    }

    /// ffmpeg's own words, for a failure.
    fn failed(&mut self, what: String) -> ExportError {
        self.stdin = None;
        let _ = self.child.wait();
        let said = self
            .stderr
            .take()
            .and_then(|h| h.join().ok())
            .unwrap_or_default();
        let said = said.trim();
        ExportError::Write {
            path: self.path.clone(),
            message: if said.is_empty() {
                what
            } else {
                format!("{what}: ffmpeg said: {said}")
            },
        }
    }
}

impl FrameSink for Mp4Sink {
    fn frame(&mut self, rgb: &[u8]) -> Result<(), ExportError> {
        let r = match self.stdin.as_mut() {
            Some(s) => s.write_all(rgb),
            None => Ok(()),
        };
        r.map_err(|e| self.failed(format!("ffmpeg stopped reading frames ({e})")))
    }

    fn finish(mut self: Box<Self>) -> Result<(), ExportError> {
        self.stdin = None;
        let status = self
            .child
            .wait()
            .map_err(|e| write_err(&self.path, format!("waiting for ffmpeg: {e}")))?;
        if status.success() {
            return Ok(());
        }
        let what = format!("ffmpeg exited with {status}");
        Err(self.failed(what))
    }
}
