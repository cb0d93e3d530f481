//! `attnscope relevancy FILE --spatial CAMERA`: one step's image-space map of a camera, upright.

use serde::Serialize;

use crate::analysis::AnalysisError;
use crate::episode::{Episode, SpatialMap};

/// The map of one step.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SpatialReport {
    pub camera: String,
    pub method: String,
    pub target: String,
    pub step: usize,
    pub t: Option<i64>,
    pub height: usize,
    pub width: usize,
    /// The module whose feature map it is, where the file says.
    pub module: Option<String>,
    /// [height][width], row 0 at the top of the frame as it is shown.
    pub map: Vec<Vec<f64>>,
    /// Where the map is 0 at every position: "zero everywhere: why".
    pub zero: Option<String>,
}

impl SpatialReport {
    /// The map `info` (found by the request: [`crate::analysis::request`]) at `step`.
    pub fn new(
        ep: &Episode,
        info: &SpatialMap,
        step: usize,
    ) -> Result<SpatialReport, AnalysisError> {
        let a = ep.read_spatial(info, step)?;
        Ok(SpatialReport {
            camera: info.camera.clone(),
            method: info.method.clone(),
            target: info.target.clone(),
            step,
            t: ep.t.get(step).copied(),
            height: info.height,
            width: info.width,
            module: info.module.clone(),
            map: a.rows().into_iter().map(|r| r.to_vec()).collect(),
            zero: crate::analysis::views::spatial_zero_why(
                ep,
                &info.method,
                &info.target,
                &info.camera,
                step,
            ),
        })
    }

    /// The map as rows of numbers.
    pub fn text(&self) -> String {
        let mut s = format!(
            "{} of target {} · camera {} · step {} · {}x{}{}\n",
            self.method,
            self.target,
            self.camera,
            self.step,
            self.height,
            self.width,
            self.module
                .as_ref()
                .map(|m| format!(" · module {m}"))
                .unwrap_or_default()
        );
        if let Some(why) = &self.zero {
            s += why;
            s.push('\n');
            return s;
        }
        for row in &self.map {
            let cells: Vec<String> = row.iter().map(|x| format!("{x:9.3e}")).collect();
            s += &cells.join(" ");
            s.push('\n');
        }
        s
    }
}
