//! `/frames/<camera>` [T, H, W, 3] or [T, H, W]: the cameras, their orientation, and one frame
//! turned upright.

use ndarray::{Array3, Axis};

use crate::episode::tree::{join, Dtype, Node, Sel, Tree};
use crate::episode::{Camera, EpisodeError, Frame, Origin};

use super::checks::{shape_of, StepAxis};

/// The cameras under `/frames`.
pub(super) fn read_cameras(tr: &dyn Tree, axis: &StepAxis) -> Result<Vec<Camera>, EpisodeError> {
    let file = tr.file();
    let mut cameras = Vec::new();
    if tr.node("frames")? == Node::Group {
        for name in tr.members("frames")? {
            let p = join("frames", &name);
            let Some((shape, dtype)) = shape_of(tr, &p)? else {
                continue;
            };
            if dtype != Dtype::UInt(1) {
                return Err(EpisodeError::invalid(
                    file,
                    format!("dataset '{p}'"),
                    "uint8 pixels",
                    dtype.describe(),
                ));
            }
            let channels = match shape.len() {
                3 => 1,
                4 if shape[3] == 3 => 3,
                4 if shape[3] == 1 => 1,
                _ => {
                    return Err(EpisodeError::invalid(
                        file,
                        format!("dataset '{p}'"),
                        "[T, H, W, 3] or [T, H, W]",
                        format!("shape {shape:?}"),
                    ))
                }
            };
            axis.check(tr, &p, &shape)?;
            let origin = read_origin(tr, &p)?;
            cameras.push(Camera {
                name,
                height: shape[1],
                width: shape[2],
                channels,
                origin,
            });
        }
    }
    Ok(cameras)
}

/// A camera's `origin`; where the dataset has none, an `origin` attr on `/frames` applies to
/// every camera (how a pickle, whose arrays carry no attributes, says it).
fn read_origin(tree: &dyn Tree, path: &str) -> Result<Origin, EpisodeError> {
    let own = tree.attr(path, "origin")?;
    let own = match own {
        Some(a) => Some(a),
        None => match path.rsplit_once('/') {
            Some((parent, _)) => tree.attr(parent, "origin")?,
            None => None,
        },
    };
    match own {
        None => Ok(Origin::Upper),
        Some(a) => match a.as_str() {
            Some("upper") => Ok(Origin::Upper),
            Some("lower") => Ok(Origin::Lower),
            _ => Err(EpisodeError::invalid(
                tree.file(),
                format!("attr 'origin' of '{path}'"),
                "\"upper\" or \"lower\"",
                a.describe(),
            )),
        },
    }
}

/// Reads one frame and turns it upright: `[H, W, C]`.
pub(crate) fn read_frame_upright(
    tree: &dyn Tree,
    path: &str,
    camera: &str,
    step: usize,
    origin: Origin,
) -> Result<Frame, EpisodeError> {
    let a = tree.read_u8(path, Sel::Index(step))?;
    let shape = a.shape().to_vec();
    let a: Array3<u8> = match shape.len() {
        2 => a
            .into_shape_with_order((shape[0], shape[1], 1))
            .map_err(|e| EpisodeError::invalid(tree.file(), path, "[H, W]", e.to_string()))?,
        3 => a
            .into_dimensionality()
            .map_err(|e| EpisodeError::invalid(tree.file(), path, "[H, W, C]", e.to_string()))?,
        _ => {
            return Err(EpisodeError::invalid(
                tree.file(),
                format!("one frame of '{path}'"),
                "[H, W, 3] or [H, W]",
                format!("shape {shape:?}"),
            ))
        }
    };
    let pixels = match origin {
        Origin::Upper => a,
        Origin::Lower => {
            let mut a = a;
            a.invert_axis(Axis(0));
            a.as_standard_layout().to_owned()
        }
    };
    Ok(Frame {
        camera: camera.to_string(),
        step,
        pixels,
    })
}
