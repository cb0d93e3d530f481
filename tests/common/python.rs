//! The Python the tests run (the NumPy reference, h5py writers): `$ATTNSCOPE_PYTHON`, else
//! `<crate>/.venv/bin/python` (scripts/bootstrap makes it), else `python3`. Include with
//! `#[path = "common/python.rs"] mod python;`.

use std::path::PathBuf;

pub fn python() -> PathBuf {
    if let Some(p) = std::env::var_os("ATTNSCOPE_PYTHON") {
        return PathBuf::from(p);
    }
    let venv = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(".venv/bin/python");
    if venv.exists() {
        return venv;
    }
    PathBuf::from("python3")
}
