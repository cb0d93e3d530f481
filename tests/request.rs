//! The one request layer (`analysis::request`): every wrong request is found by it and said in
//! one way, by the library, by every command of the command line and by the export alike.

#[path = "common/fixtures.rs"]
mod fixtures;
#[path = "common/python.rs"]
mod python;

use std::path::Path;
use std::process::Command;

use attnscope::analysis::request::{
    parse_head, MapAsked, Need, Request, RequestError, Steps, TargetRule,
};
use attnscope::analysis::views::AttentionChoice;
use attnscope::analysis::Cache;
use attnscope::episode::{self, Episode};
use attnscope::export::{self, ExportError, ExportOptions};
use attnscope::relevancy::Method;

fn open(address: &str) -> Episode {
    episode::open_one(address).unwrap()
}

fn small() -> String {
    fixtures::episode("baku_small.h5")
}

fn demo() -> String {
    format!(
        "{}#demo_0",
        fixtures::episode("KITCHEN_SCENE1_put_the_black_bowl_on_the_plate_demo.hdf5")
    )
}

fn faith_file() -> String {
    fixtures::address("faithfulness/baku_arch.h5")
}

/// The message of a request that fails, with whether it was a usage error.
fn error(ep: &Episode, r: Request) -> (String, bool) {
    let e = r.resolve(ep).unwrap_err();
    (e.to_string(), e.is_usage())
}

fn run(args: &[&str]) -> (Option<i32>, String) {
    let o = Command::new(env!("CARGO_BIN_EXE_attnscope"))
        .args(args)
        .output()
        .unwrap();
    (
        o.status.code(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

/// The command line prints the layer's own message, once, with its exit code.
fn says(args: &[&str], code: i32, message: &str) {
    let (got, stderr) = run(args);
    assert_eq!(got, Some(code), "{args:?}: {stderr}");
    assert_eq!(stderr, format!("attnscope: {message}\n"), "{args:?}");
}

fn map(method: &str) -> Option<MapAsked> {
    Some(MapAsked {
        method: method.into(),
        ..MapAsked::default()
    })
}

#[test]
fn steps_are_checked_once_for_every_command_and_the_export() {
    let f = small();
    let ep = open(&f);
    let a = &ep.address;
    let want = format!("{a}: step 12 out of range (valid: 0..=11)");
    let (msg, usage) = error(
        &ep,
        Request {
            steps: Steps::Listed(vec![3, 12]),
            ..Request::default()
        },
    );
    assert_eq!((msg.as_str(), usage), (want.as_str(), true));
    let d = tempfile::tempdir().unwrap();
    let out = d.path().to_str().unwrap();
    for args in [
        vec!["relevancy", &f, "--step", "12"],
        vec!["relevancy", &f, "--step", "12", "--spatial", "agentview"],
        vec!["print", &f, "--step", "12"],
        vec!["export", &f, "--step", "12", "--out", out],
        vec!["export", &f, "--steps", "10:12", "--out", out],
    ] {
        says(&args, 2, &want);
    }
    // The export's library entry (the app's `s`) says the same.
    let e = export::export_step(&ep, &Cache::new(), &ExportOptions::default(), 12, d.path())
        .unwrap_err();
    assert!(matches!(
        e,
        ExportError::Usage(RequestError::StepOutOfRange { .. })
    ));
    assert_eq!(e.to_string(), want);
    // A range that is none.
    let want = "--steps \"3-4\": expected A:B with A <= B, e.g. 0:9 (both included; valid \
                steps: 0..=11)";
    says(&["export", &f, "--steps", "3-4", "--out", out], 2, want);
    let (msg, _) = error(
        &ep,
        Request {
            steps: Steps::Range("9:3".into()),
            ..Request::default()
        },
    );
    assert!(
        msg.starts_with("--steps \"9:3\": expected A:B with A <= B"),
        "{msg}"
    );
    // A screen's cursor may stand at step 0 of an empty episode, nowhere past the last.
    let r = Request {
        steps: Steps::Cursor(11),
        ..Request::default()
    };
    assert_eq!(r.resolve(&ep).unwrap().steps, [11]);
    assert!(
        std::fs::read_dir(out).unwrap().next().is_none(),
        "nothing written"
    );
    // The faithfulness command (its own fixture: 6 steps).
    let ff = faith_file();
    let fe = open(&ff);
    says(
        &["faithfulness", &ff, "--step", "6"],
        2,
        &format!("{}: step 6 out of range (valid: 0..=5)", fe.address),
    );
}

#[test]
fn targets_and_methods_by_name() {
    let f = small();
    let ep = open(&f);
    let a = &ep.address;
    let unknown = format!("{a}: unknown target \"nope\" (valid: action, action_features)");
    for args in [
        vec!["relevancy", &f, "--target", "nope"],
        vec!["print", &f, "--target", "nope"],
    ] {
        says(&args, 2, &unknown);
    }
    let r = Request {
        target: Some("action_features".into()),
        ..Request::default()
    };
    assert_eq!(
        r.resolve(&ep).unwrap().target.as_deref(),
        Some("action_features")
    );
    // The default: the first target.
    let r = Request::default().resolve(&ep).unwrap();
    assert_eq!(r.target.as_deref(), Some("action"));
    // Methods: the core's, then the file's maps, listed where a name is none of them.
    let want = format!(
        "{a}: unknown method \"lrp\" (valid: chefer, raw, rollout, grad-rollout, gradcam, gradsam)"
    );
    for args in [
        vec!["relevancy", &f, "--method", "lrp"],
        vec!["print", &f, "--method", "lrp"],
        vec!["summary", &f, "--method", "lrp"],
    ] {
        let code = if args[0] == "summary" { 1 } else { 2 };
        says(&args, code, &want);
    }
    let r = Request {
        map: map("grad-rollout"),
        ..Request::default()
    };
    assert_eq!(r.resolve(&ep).unwrap().params.method, Method::GradRollout);
    // A target the faithfulness evaluation did not judge.
    let ff = faith_file();
    let fe = open(&ff);
    let (msg, usage) = error(
        &fe,
        Request {
            target: Some("nope".into()),
            target_rule: TargetRule::Evaluated,
            ..Request::default()
        },
    );
    assert_eq!(
        msg,
        format!(
            "{}: target \"nope\" was not evaluated (evaluated: action, action_features)",
            fe.address
        )
    );
    assert!(usage);
    says(&["faithfulness", &ff, "--target", "nope"], 2, &msg);
    // Shapley is a method of the file that has the values.
    let r = Request {
        map: map("shapley"),
        ..Request::default()
    };
    assert_eq!(r.resolve(&fe).unwrap().params.method, Method::Shapley);
    assert!(r.resolve(&ep).is_err());
}

#[test]
fn what_the_episode_must_hold_exits_1() {
    let d = demo();
    let ep = open(&d);
    let a = &ep.address;
    for (need, cmd, words) in [
        (
            Need::Explain,
            "relevancy",
            "the episode has no attention to explain",
        ),
        (
            Need::Evaluate,
            "faithfulness",
            "the episode has no attention, so no map to evaluate",
        ),
    ] {
        let (msg, usage) = error(
            &ep,
            Request {
                need: Some(need),
                ..Request::default()
            },
        );
        assert_eq!(msg, format!("{a}: {words}"));
        assert!(!usage);
        says(&[cmd, &d], 1, &msg);
    }
    let f = small();
    says(
        &["diff", &f, &d],
        1,
        &format!("{a}: the episode has no attention: its relevancy shares cannot be compared"),
    );
    // Without attention, nothing is computed: the map and target as given (a summary lists
    // demonstrations beside episodes, an export writes their frames).
    let r = Request {
        map: map("lrp"),
        target: Some("anything".into()),
        ..Request::default()
    }
    .resolve(&ep)
    .unwrap();
    assert_eq!(r.params.method, Method::Precomputed("lrp"));
    // An episode with attention but no faithfulness group is told how to make one.
    let sp = fixtures::address("spatial/spatial.h5");
    let se = open(&sp);
    let (msg, usage) = error(
        &se,
        Request {
            need: Some(Need::Evaluate),
            ..Request::default()
        },
    );
    assert!(
        msg.starts_with(&format!("{}: no faithfulness group", se.address)),
        "{msg}"
    );
    assert!(!usage);
    says(&["faithfulness", &sp], 1, &msg);
}

#[test]
fn a_method_of_one_target_needs_a_gradient() {
    let dir = tempfile::tempdir().unwrap();
    let f = dir.path().join("nograd.h5");
    std::fs::copy(small(), &f).unwrap();
    let script = format!(
        "import h5py\nwith h5py.File({:?}, 'r+') as f:\n    del f['steps/grad']\n",
        f.display().to_string()
    );
    let st = Command::new(python::python())
        .args(["-c", &script])
        .status()
        .unwrap();
    assert!(st.success());
    let f = f.to_string_lossy().into_owned();
    let ep = open(&f);
    assert!(ep.targets.is_empty() && ep.layout.is_some());
    let want = format!(
        "{}: method chefer needs a target's gradient, and the file has no steps/grad (methods \
         without one: raw, rollout)",
        ep.address
    );
    let (msg, usage) = error(
        &ep,
        Request {
            map: map("chefer"),
            gradient: true,
            ..Request::default()
        },
    );
    assert_eq!((msg.as_str(), usage), (want.as_str(), false));
    let out = dir.path().join("out");
    let out = out.to_str().unwrap();
    for args in [
        vec!["relevancy", &f],
        vec!["export", &f, "--out", out],
        vec!["diff", &f, &f],
    ] {
        says(&args, 1, &want);
    }
    let e = export::export_step(
        &ep,
        &Cache::new(),
        &ExportOptions::default(),
        0,
        Path::new(out),
    )
    .unwrap_err();
    assert!(matches!(e, ExportError::Unmet(_)) && !e.is_usage(), "{e}");
    // Raw needs none; a screen draws why the map is empty instead of refusing.
    for r in [
        Request {
            map: map("raw"),
            gradient: true,
            ..Request::default()
        },
        Request {
            map: map("chefer"),
            ..Request::default()
        },
    ] {
        assert!(r.resolve(&ep).is_ok(), "{r:?}");
    }
}

#[test]
fn attention_layers_heads_and_image_space_maps() {
    let f = small();
    let ep = open(&f);
    let a = &ep.address;
    let attention = |layer, head| Request {
        attention: Some(AttentionChoice { layer, head }),
        ..Request::default()
    };
    let r = attention(-1, Some(1)).resolve(&ep).unwrap();
    assert_eq!(r.layers.len(), 1);
    assert_eq!(r.layers[0].1, 1, "the last of 2 layers");
    assert_eq!(
        error(&ep, attention(2, None)).0,
        format!("{a}: layer 2 out of range (valid: 0..=1, or -2..=-1)")
    );
    assert_eq!(
        error(&ep, attention(-3, None)).0,
        format!("{a}: layer -3 out of range (valid: 0..=1, or -2..=-1)")
    );
    let head = format!("{a}: head 2 out of range (valid: 0..=1 or mean)");
    assert_eq!(error(&ep, attention(0, Some(2))).0, head);
    let d = tempfile::tempdir().unwrap();
    let out = d.path().to_str().unwrap();
    says(&["export", &f, "--head", "2", "--out", out], 2, &head);
    assert_eq!(parse_head("mean"), Ok(None));
    assert_eq!(parse_head("3"), Ok(Some(3)));
    let bad = parse_head("first").unwrap_err();
    assert_eq!(
        bad.to_string(),
        "--head \"first\": expected a head number or `mean`"
    );
    says(
        &["export", &f, "--head", "first", "--out", out],
        2,
        &bad.to_string(),
    );
    // An encoder-decoder names the stack whose layer is out of range.
    let ed = open(&fixtures::episode("encdec.h5"));
    let (msg, _) = error(&ed, attention(7, None));
    assert!(msg.contains("layer 7 out of range of the "), "{msg}");
    // Image-space maps: by camera and method, the held ones listed; the frame map by method.
    let sp = fixtures::address("spatial/spatial.h5");
    let se = open(&sp);
    let spatial = |camera: &str, method: &str| Request {
        spatial: Some((camera.into(), method.into())),
        ..Request::default()
    };
    let r = spatial("agentview", "gradcam").resolve(&se).unwrap();
    let m = r.spatial.unwrap();
    assert_eq!(
        (m.camera.as_str(), m.method.as_str()),
        ("agentview", "gradcam")
    );
    let (msg, usage) = error(&se, spatial("eye_in_hand", "gradcam"));
    assert!(usage);
    assert_eq!(
        msg,
        format!(
            "{}: unknown image-space map (method/target/camera) \"gradcam/action/eye_in_hand\" \
             (valid: {})",
            se.address,
            se.spatial
                .iter()
                .map(|m| format!("{}/{}/{}", m.method, m.target, m.camera))
                .collect::<Vec<_>>()
                .join(", ")
        )
    );
    says(
        &[
            "relevancy",
            &sp,
            "--spatial",
            "eye_in_hand",
            "--spatial-method",
            "gradcam",
        ],
        2,
        &msg,
    );
    let frame = |m: &str| Request {
        frame_map: Some(m.into()),
        ..Request::default()
    };
    assert_eq!(frame("none").resolve(&se).unwrap().frame_map, None);
    assert_eq!(
        frame("gradcam").resolve(&se).unwrap().frame_map.as_deref(),
        Some("gradcam")
    );
    assert_eq!(
        error(&se, frame("saliency")).0,
        format!(
            "--frame-map \"saliency\": {} has no image-space map by that method (it holds \
             grad_x_act, gradcam; or `none`)",
            se.address
        )
    );
    assert_eq!(
        error(&ep, frame("saliency")).0,
        format!(
            "--frame-map \"saliency\": {a} has no image-space map by that method (it holds no \
             image-space maps; or `none`)"
        )
    );
}
