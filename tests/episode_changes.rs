//! Files that change under the reader: removed, replaced, truncated in place, or rewritten
//! with more steps. Reads fail with a message naming the file, never a crash; opening again
//! (the app's reload) picks up what the file holds now.

use std::path::Path;

use attnscope::episode::{self, Episode};

#[path = "common/fixtures.rs"]
mod fixtures;
use fixtures::episode_path as fixture;

fn open(p: &Path) -> Episode {
    episode::open_one(&p.to_string_lossy()).unwrap()
}

fn read_all(ep: &Episode) -> Result<(), String> {
    for s in 0..ep.steps {
        ep.read_step(s, Some("action")).map_err(|e| e.to_string())?;
        for c in &ep.cameras {
            ep.read_frame(&c.name, s).map_err(|e| e.to_string())?;
        }
    }
    Ok(())
}

#[test]
fn removed_before_the_first_read() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("ep.h5");
    std::fs::copy(fixture("baku_small.h5"), &p).unwrap();
    let ep = open(&p);
    std::fs::remove_file(&p).unwrap();
    let err = ep.read_step(0, Some("action")).unwrap_err().to_string();
    assert!(
        err.contains("ep.h5") && err.contains("reopening the file"),
        "{err}"
    );
    assert!(episode::open(&p.to_string_lossy()).is_err());
}

#[test]
fn removed_while_being_read_keeps_reading_what_was_opened() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("ep.h5");
    std::fs::copy(fixture("baku_small.h5"), &p).unwrap();
    let ep = open(&p);
    let before = ep.read_step(3, Some("action")).unwrap();
    std::fs::remove_file(&p).unwrap();
    // The open handle still holds the old file: the same numbers, no crash.
    assert_eq!(ep.read_step(3, Some("action")).unwrap(), before);
}

#[test]
fn replaced_by_a_longer_episode_reload_sees_the_new_steps() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("ep.h5");
    std::fs::copy(fixture("baku_f64_padded.h5"), &p).unwrap();
    let ep = open(&p);
    assert_eq!(ep.steps, 8);
    // The recorder writes to a .part file and renames it over the old one.
    let part = dir.path().join("ep.h5.part");
    std::fs::copy(fixture("baku_small.h5"), &part).unwrap();
    std::fs::rename(&part, &p).unwrap();
    // The old episode's metadata no longer describes the file: it says so.
    let err = read_all(&ep).unwrap_err();
    assert!(
        err.contains("ep.h5") && err.contains("changed since it was opened"),
        "{err}"
    );
    let again = open(&p);
    assert_eq!(again.steps, 12);
    read_all(&again).unwrap();
}

#[test]
fn truncated_in_place_after_opening() {
    let src = std::fs::read(fixture("baku_small.h5")).unwrap();
    for keep in [src.len() / 3, src.len() / 2, src.len() - 100] {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("ep.h5");
        std::fs::write(&p, &src).unwrap();
        let ep = open(&p);
        // Truncate the same inode: the reader's next open sees a short file.
        std::fs::OpenOptions::new()
            .write(true)
            .open(&p)
            .unwrap()
            .set_len(keep as u64)
            .unwrap();
        let e = read_all(&ep).unwrap_err();
        assert!(
            e.contains("ep.h5") && e.contains("changed since it was opened"),
            "{e}"
        );
        // Opened again: refused as truncated, or (issue 21) with the steps it still holds
        // whole, each the original's, and saying it is cut short.
        match episode::open(&p.to_string_lossy()) {
            Err(e) => assert!(e.to_string().contains("truncated"), "{e}"),
            Ok(eps) => {
                let cut = &eps[0];
                let inc = cut.incomplete.as_ref().expect("a cut file says so");
                assert_eq!(inc.cut, Some((keep as u64, src.len() as u64)));
                assert!(cut.steps < ep.steps, "{keep}: {} steps", cut.steps);
                let whole = open(&fixture("baku_small.h5"));
                for s in 0..cut.steps {
                    assert_eq!(
                        cut.read_step(s, Some("action")).unwrap(),
                        whole.read_step(s, Some("action")).unwrap()
                    );
                }
            }
        }
    }
}

#[test]
fn truncated_while_its_handle_is_open() {
    let src = std::fs::read(fixture("baku_small.h5")).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("ep.h5");
    std::fs::write(&p, &src).unwrap();
    let ep = open(&p);
    ep.read_step(0, Some("action")).unwrap();
    std::fs::OpenOptions::new()
        .write(true)
        .open(&p)
        .unwrap()
        .set_len((src.len() / 2) as u64)
        .unwrap();
    // Chunks past the new end cannot be read: errors naming the file, no crash.
    if let Err(e) = read_all(&ep) {
        assert!(e.contains("ep.h5"), "{e}");
    }
}
