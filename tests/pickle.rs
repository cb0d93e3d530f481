//! The pickle machine against pickles written by real NumPy 1.26 and 2.x (protocols 0 to 5),
//! malicious pickles, handcrafted broken ones, truncations and mutations.
//!
//! The fixtures and their expected contents (expected_np<M>.json) are written by
//! tests/fixtures/make_pickles.py; the descriptions are checked here independently of any
//! pickle library.

use std::path::{Path, PathBuf};

use attnscope::episode::pickle::{self, ArrayData, DType, Limits, PickleError, Value};
use proptest::prelude::*;
use serde_json::Value as Json;

fn dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/pickles")
}

fn read(name: &str) -> Vec<u8> {
    std::fs::read(dir().join(name)).unwrap_or_else(|e| panic!("{name}: {e}"))
}

fn manifest(major: u32) -> Json {
    let text = std::fs::read_to_string(dir().join(format!("expected_np{major}.json"))).unwrap();
    serde_json::from_str(&text).unwrap()
}

/// Every (file, description) of both manifests.
fn fixture_files() -> Vec<(String, Json)> {
    let mut out = Vec::new();
    for major in [1, 2] {
        let m = manifest(major);
        for f in m["files"].as_array().unwrap() {
            let file = f["file"].as_str().unwrap().to_string();
            let desc = m["fixtures"][f["fixture"].as_str().unwrap()].clone();
            out.push((file, desc));
        }
    }
    out
}

fn small_fixture_names() -> Vec<String> {
    fixture_files()
        .into_iter()
        .map(|(f, _)| f)
        .filter(|f| !f.contains("_big_"))
        .collect()
}

fn hex(s: &str) -> Vec<u8> {
    (0..s.len() / 2)
        .map(|i| u8::from_str_radix(&s[2 * i..2 * i + 2], 16).unwrap())
        .collect()
}

fn same_float(x: f64, bits: u64) -> bool {
    x.to_bits() == bits || (x.is_nan() && f64::from_bits(bits).is_nan())
}

/// Checks a value against its description; the error names the path to the difference.
fn check(v: &Value, d: &Json, path: &str) -> Result<(), String> {
    let fail = |what: String| Err(format!("{path}: {what}"));
    let t = d["t"].as_str().unwrap();
    let items = |v: &[Value], kind: &str| -> Result<(), String> {
        let want = d["items"].as_array().unwrap();
        if v.len() != want.len() {
            return Err(format!(
                "{path}: {kind} of {} items, expected {}",
                v.len(),
                want.len()
            ));
        }
        for (i, (x, w)) in v.iter().zip(want).enumerate() {
            check(x, w, &format!("{path}[{i}]"))?;
        }
        Ok(())
    };
    match (t, v) {
        ("none", Value::None) => Ok(()),
        ("bool", Value::Bool(b)) if Some(*b) == d["v"].as_bool() => Ok(()),
        ("int", Value::Int(i)) if Some(*i) == d["v"].as_i64() => Ok(()),
        ("bigint", Value::BigInt(s)) if Some(s.as_str()) == d["v"].as_str() => Ok(()),
        ("float", Value::Float(x)) if same_float(*x, d["bits"].as_u64().unwrap()) => Ok(()),
        ("str", Value::Str(s)) if Some(s.as_str()) == d["v"].as_str() => Ok(()),
        ("bytes", Value::Bytes(b)) if *b == hex(d["hex"].as_str().unwrap()) => Ok(()),
        ("list", Value::List(v)) => items(v, "list"),
        ("tuple", Value::Tuple(v)) => items(v, "tuple"),
        ("set", Value::Set(v)) => items(v, "set"),
        ("dict", Value::Dict(entries)) => {
            let want = d["items"].as_array().unwrap();
            if entries.len() != want.len() {
                return fail(format!(
                    "dict of {} entries, expected {}",
                    entries.len(),
                    want.len()
                ));
            }
            for ((k, x), w) in entries.iter().zip(want) {
                check(k, &w[0], &format!("{path} key"))?;
                check(x, &w[1], &format!("{path}[{k}]"))?;
            }
            Ok(())
        }
        ("array", Value::Array(a)) => check_array(a, d).map_err(|e| format!("{path}: {e}")),
        _ => fail(format!("found {v}, expected {d}")),
    }
}

fn check_array(a: &pickle::NdArray, d: &Json) -> Result<(), String> {
    let dtype = d["dtype"].as_str().unwrap();
    if a.dtype().name() != dtype {
        return Err(format!("dtype {}, expected {dtype}", a.dtype()));
    }
    let shape: Vec<usize> = d["shape"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_u64().unwrap() as usize)
        .collect();
    if a.shape() != shape {
        return Err(format!("shape {:?}, expected {shape:?}", a.shape()));
    }
    if let Some(sum) = d.get("checksum") {
        let f = a.to_f64().map_err(|e| e.to_string())?;
        let flat: Vec<f64> = f.iter().copied().collect();
        let mut c: u64 = 0;
        for (i, x) in flat.iter().enumerate() {
            c = c.wrapping_add(x.to_bits().wrapping_mul(i as u64 + 1));
        }
        if c != sum.as_u64().unwrap() {
            return Err(format!("checksum {c}, expected {sum}"));
        }
        for s in d["samples"].as_array().unwrap() {
            let i = s[0].as_u64().unwrap() as usize;
            if !same_float(flat[i], s[1].as_u64().unwrap()) {
                return Err(format!("element {i} is {}", flat[i]));
            }
        }
        return Ok(());
    }
    let want = d["data"].as_array().unwrap();
    if a.len() != want.len() {
        return Err(format!("{} elements, expected {}", a.len(), want.len()));
    }
    let ints = |v: Vec<i128>| -> Result<(), String> {
        for (i, (x, w)) in v.iter().zip(want).enumerate() {
            let w = w
                .as_i64()
                .map(i128::from)
                .or(w.as_u64().map(i128::from))
                .unwrap();
            if *x != w {
                return Err(format!("element {i} is {x}, expected {w}"));
            }
        }
        Ok(())
    };
    match a.data() {
        ArrayData::F16(_) | ArrayData::F32(_) | ArrayData::F64(_) => {
            let f = a.to_f64().map_err(|e| e.to_string())?;
            for (i, (x, w)) in f.iter().zip(want).enumerate() {
                if !same_float(*x, w.as_u64().unwrap()) {
                    return Err(format!("element {i} is {x}, expected bits {w}"));
                }
            }
            Ok(())
        }
        ArrayData::Bool(v) => {
            let w: Vec<bool> = want.iter().map(|x| x.as_bool().unwrap()).collect();
            (v == &w)
                .then_some(())
                .ok_or(format!("{v:?}, expected {w:?}"))
        }
        ArrayData::I8(v) => ints(v.iter().map(|&x| x.into()).collect()),
        ArrayData::I16(v) => ints(v.iter().map(|&x| x.into()).collect()),
        ArrayData::I32(v) => ints(v.iter().map(|&x| x.into()).collect()),
        ArrayData::I64(v) => ints(v.iter().map(|&x| x.into()).collect()),
        ArrayData::U8(v) => ints(v.iter().map(|&x| x.into()).collect()),
        ArrayData::U16(v) => ints(v.iter().map(|&x| x.into()).collect()),
        ArrayData::U32(v) => ints(v.iter().map(|&x| x.into()).collect()),
        ArrayData::U64(v) => ints(v.iter().map(|&x| x.into()).collect()),
        ArrayData::Str(v) => {
            let w: Vec<&str> = want.iter().map(|x| x.as_str().unwrap()).collect();
            (v == &w)
                .then_some(())
                .ok_or(format!("{v:?}, expected {w:?}"))
        }
        ArrayData::Bytes(v) => {
            let w: Vec<Vec<u8>> = want.iter().map(|x| hex(x.as_str().unwrap())).collect();
            (v == &w)
                .then_some(())
                .ok_or(format!("{v:?}, expected {w:?}"))
        }
    }
}

#[test]
fn real_numpy_pickles_decode_to_what_python_wrote() {
    let files = fixture_files();
    // NumPy 1 and 2, six fixtures in protocols 0 to 5 each, and one big file each.
    assert_eq!(files.len(), 2 * (6 * 6 + 1));
    let mut failures = Vec::new();
    for (file, desc) in &files {
        match pickle::load(&read(file)) {
            Ok(v) => {
                if let Err(e) = check(&v, desc, "") {
                    failures.push(format!("{file}: {e}"));
                }
            }
            Err(e) => failures.push(format!("{file}: {e}")),
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

#[test]
fn the_checker_catches_differences() {
    // The comparison above must be able to fail: a changed element, dtype or key is noticed.
    let file = "np2_dtypes_p4.pkl";
    let v = pickle::load(&read(file)).unwrap();
    let m = manifest(2);
    let mut d = m["fixtures"]["dtypes"].clone();
    check(&v, &d, "").unwrap();
    d["items"][0][1]["data"][1] = Json::from(0u64);
    assert!(check(&v, &d, "").unwrap_err().contains("element 1"));
    let mut d = m["fixtures"]["dtypes"].clone();
    d["items"][0][1]["dtype"] = Json::from("float32");
    assert!(check(&v, &d, "").is_err());
    let mut d = m["fixtures"]["dtypes"].clone();
    d["items"][3][0]["v"] = Json::from("int9");
    assert!(check(&v, &d, "").is_err());
}

#[test]
fn the_episode_tree_is_convenient_to_read() {
    for file in [
        "np1_episode_p2.pkl",
        "np2_episode_p5.pkl",
        "np1_episode_p0.pkl",
    ] {
        let v = pickle::load(&read(file)).unwrap();
        assert_eq!(
            v.get("format").and_then(Value::as_str),
            Some("attnscope.episode")
        );
        assert_eq!(v.get("format_version").and_then(Value::as_i64), Some(1));
        // np.int64(3) is a plain int.
        assert_eq!(v.get_path("meta/episode_index"), Some(&Value::Int(3)));
        assert_eq!(
            v.get_path("tokens/label").and_then(Value::as_str_list),
            Some(vec![
                "lang",
                "agentview",
                "eye_in_hand",
                "proprio",
                "action"
            ])
        );
        let attn = v
            .get_path("steps/attn/self")
            .and_then(Value::as_array)
            .unwrap();
        assert_eq!(attn.dtype(), DType::F32);
        assert_eq!(attn.shape(), &[3, 2, 2, 5, 5]);
        let view = attn.view::<f32>().unwrap();
        let step1 = attn.to_f64_at(1).unwrap();
        assert_eq!(step1.shape(), &[2, 2, 5, 5]);
        assert_eq!(step1[[1, 0, 2, 3]], f64::from(view[[1, 1, 0, 2, 3]]));
        // Rows of attention sum to one.
        let row: f64 = (0..5).map(|k| step1[[0, 1, 4, k]]).sum();
        assert!((row - 1.0).abs() < 1e-5, "{row}");
        assert!(attn.view::<f64>().is_none());
        assert!(attn.to_u8().is_err());
        assert!(attn.to_f64_at(3).is_err());
        let frames = v
            .get_path("frames/agentview")
            .and_then(Value::as_array)
            .unwrap();
        assert_eq!(frames.to_u8_at(2).unwrap().shape(), &[8, 8, 3]);
        assert_eq!(
            v.get_path("frames/origin").and_then(Value::as_str),
            Some("lower")
        );
        let success = v
            .get_path("steps/success")
            .and_then(Value::as_array)
            .unwrap();
        assert_eq!(success.to_i64().unwrap().as_slice().unwrap(), &[0, 0, 1]);
        assert_eq!(
            v.get_path("steps/grad/action/description")
                .and_then(Value::as_str)
                .map(|s| s.starts_with("0.5*")),
            Some(true)
        );
        let keys: Vec<&str> = v.str_entries().map(|(k, _)| k).collect();
        assert_eq!(
            keys,
            [
                "format",
                "format_version",
                "meta",
                "tokens",
                "steps",
                "frames"
            ]
        );
        assert!(v.get_path("steps/nothing").is_none());
        assert!(format!("{v}").contains("ndarray(float32, shape=[3, 2, 2, 5, 5])"));
    }
}

#[test]
fn strings_arrays_and_scalars() {
    let v = pickle::load(&read("np1_strings_p4.pkl")).unwrap();
    let labels = v.get("labels").and_then(Value::as_array).unwrap();
    assert_eq!(labels.dtype(), DType::Str { chars: 11 });
    assert_eq!(labels.to_strings().unwrap()[2], "eye_in_hand");
    assert!(labels.to_f64().is_err());
    let b = v.get("bytes").and_then(Value::as_array).unwrap();
    assert_eq!(b.to_strings().unwrap(), vec!["ab", "", "xyz"]);
    let s = pickle::load(&read("np2_scalars_p2.pkl")).unwrap();
    assert_eq!(s.get("f32"), Some(&Value::Float(1.5)));
    assert_eq!(s.get("u64_big"), Some(&Value::BigInt(u64::MAX.to_string())));
    assert_eq!(s.get("bool"), Some(&Value::Bool(true)));
    assert_eq!(s.get("str").and_then(Value::as_str), Some("h\u{e9}llo"));
}

#[test]
fn the_big_pickles_decode() {
    for file in ["np1_big_p4.pkl", "np2_big_p5.pkl"] {
        let bytes = read(file);
        assert!(bytes.len() > 3_000_000);
        let v = pickle::load(&bytes).unwrap();
        let a = v
            .get_path("steps/attn/self")
            .and_then(Value::as_array)
            .unwrap();
        assert_eq!(a.shape(), &[24, 4, 8, 32, 32]);
    }
}

// ----- malicious pickles -----

fn err(bytes: &[u8]) -> String {
    match pickle::load(bytes) {
        Ok(v) => panic!("loaded {v}"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn malicious_globals_are_refused_by_name() {
    let cases = [
        ("evil_os_system.pkl", "global 'os.system' is not allowed"),
        (
            "evil_posix_system.pkl",
            "global 'posix.system' is not allowed",
        ),
        (
            "evil_subprocess_popen.pkl",
            "global 'subprocess.Popen' is not allowed",
        ),
        (
            "evil_builtins_eval.pkl",
            "global 'builtins.eval' is not allowed",
        ),
        (
            "evil_np1_numpy_load.pkl",
            "global 'numpy.load' is not allowed",
        ),
        (
            "evil_np2_numpy_load.pkl",
            "global 'numpy.load' is not allowed",
        ),
        (
            "evil_custom_class.pkl",
            "global '__main__.Custom' is not allowed",
        ),
        (
            "evil_custom_class_p0.pkl",
            "global 'copy_reg._reconstructor' is not allowed",
        ),
        (
            "evil_nested_in_episode.pkl",
            "global 'posix.system' is not allowed",
        ),
        (
            "evil_np1_masked_array.pkl",
            "global 'numpy.ma.core._mareconstruct' is not allowed",
        ),
        (
            "evil_np2_masked_array.pkl",
            "global 'numpy.ma.core._mareconstruct' is not allowed",
        ),
    ];
    for (file, want) in cases {
        let e = err(&read(file));
        assert_eq!(e, format!("refusing to load pickle: {want}"), "{file}");
    }
}

#[test]
fn unsupported_arrays_are_refused_by_dtype() {
    for major in [1, 2] {
        let e = err(&read(&format!("evil_np{major}_object_array.pkl")));
        assert!(
            e.starts_with("refusing to load pickle: object arrays (dtype 'O')"),
            "{e}"
        );
        let e = err(&read(&format!("evil_np{major}_complex_array.pkl")));
        assert!(e.contains("unsupported dtype 'c16' (complex128)"), "{e}");
        let e = err(&read(&format!("evil_np{major}_datetime_array.pkl")));
        assert!(e.contains("unsupported dtype 'M8' (datetime64)"), "{e}");
        let e = err(&read(&format!("evil_np{major}_structured_array.pkl")));
        assert!(e.contains("structured"), "{e}");
    }
}

#[test]
fn every_truncation_of_every_fixture_is_refused_as_truncated() {
    for file in small_fixture_names() {
        let bytes = read(&file);
        // Every length of the small files; about a thousand evenly spread of the larger ones
        // (the tests run unoptimised).
        let step = bytes.len().div_ceil(1000);
        for n in (0..bytes.len())
            .step_by(step)
            .chain(bytes.len().saturating_sub(64)..bytes.len())
        {
            match pickle::load(&bytes[..n]) {
                Err(PickleError::Truncated {
                    offset,
                    ref expected,
                }) => {
                    assert_eq!(offset, n, "{file} cut at {n}: {expected}")
                }
                other => panic!("{file} cut at {n}: {other:?}"),
            }
        }
    }
    let bytes = read("np2_big_p5.pkl");
    for i in 0..300 {
        let n = (bytes.len() / 300) * i + i;
        let e = pickle::load(&bytes[..n]).unwrap_err();
        assert!(
            e.to_string()
                .starts_with(&format!("pickle ends mid-stream at byte {n}: ")),
            "{e}"
        );
    }
}

// ----- handcrafted broken pickles -----

#[test]
fn broken_streams_get_their_own_messages() {
    let cases: &[(&[u8], &str)] = &[
        (b"", "pickle ends mid-stream at byte 0: expected an opcode (the pickle has no STOP)"),
        (b"\x80\x04N", "pickle ends mid-stream at byte 3: expected an opcode (the pickle has no STOP)"),
        (b"\x80\x04\xff.", "refusing to load pickle: unknown opcode 0xff at byte 2"),
        (b"\x80\x04Z.", "refusing to load pickle: unknown opcode 0x5a ('Z') at byte 2"),
        (b"\x80\x06N.", "refusing to load pickle: pickle protocol 6 is newer than 5, the highest this reader knows (at byte 0)"),
        (b".", "bad pickle at byte 0 (STOP): stack underflow: the stack is empty"),
        (b"(.", "bad pickle at byte 1 (STOP): stack underflow: nothing on the stack above the last MARK"),
        (b"N\x85\x86.", "bad pickle at byte 2 (TUPLE2): stack underflow: the stack is empty"),
        (b"Na.", "bad pickle at byte 1 (APPEND): stack underflow: the stack is empty"),
        (b"NNa.", "bad pickle at byte 2 (APPEND): cannot append to a None"),
        (b"t.", "bad pickle at byte 0 (TUPLE): no MARK on the stack"),
        (b"1.", "bad pickle at byte 0 (POP_MARK): no MARK on the stack"),
        (b"0.", "bad pickle at byte 0 (POP): stack underflow: the stack is empty"),
        (b"N\x94h\x01.", "bad pickle at byte 2 (BINGET): memo reference 1 to nothing (the memo holds 1 entries)"),
        (b"j\xff\xff\xff\xff.", "bad pickle at byte 0 (LONG_BINGET): memo reference 4294967295 to nothing (the memo holds 0 entries)"),
        (b"g7\n.", "bad pickle at byte 0 (GET): memo reference 7 to nothing (the memo holds 0 entries)"),
        (b"q\x00.", "bad pickle at byte 0 (BINPUT): stack underflow: the stack is empty"),
        (b"(NNNd.", "bad pickle at byte 4 (DICT): 3 items above the MARK: keys and values must pair up"),
        (b"]]K\x01s.", "bad pickle at byte 4 (SETITEM): cannot set items of a list"),
        (b"\x80\x02\x8e\x00\x00\x00\x00\x00\x01\x00\x00.", "pickle ends mid-stream at byte 12: expected the data of a bytes object (1099511627776 bytes from byte 11, only 1 left)"),
        (b"\x8d\xff\xff\xff\xff\xff\xff\xff\xff", "pickle ends mid-stream at byte 9: expected the data of a str (18446744073709551615 bytes from byte 9, only 0 left)"),
        (b"X\x05\x00\x00\x00ab", "pickle ends mid-stream at byte 7: expected the data of a str (5 bytes from byte 5, only 2 left)"),
        (b"T\xff\xff\xff\xff.", "bad pickle at byte 0 (BINSTRING): negative length -1"),
        (b"\x95\x00\x00\x00\x00\x00\x00\x10\x00N.", "pickle ends mid-stream at byte 11: expected a frame of 4503599627370496 bytes from byte 9, only 2 left"),
        (b"X\x02\x00\x00\x00\xed\xa0.", "bad pickle at byte 0 (BINUNICODE): string is not valid UTF-8 at its byte 0 (lone surrogates are not supported)"),
        (b"I12x\n.", "bad pickle at byte 0 (INT): \"12x\" is not an integer"),
        (b"Fnope\n.", "bad pickle at byte 0 (FLOAT): \"nope\" is not a float"),
        (b"S'abc\n.", "bad pickle at byte 0 (STRING): the STRING opcode argument must be quoted"),
        (b"Iabc", "pickle ends mid-stream at byte 4: expected a newline ending the INT argument begun at byte 1"),
        (b"\x97.", "refusing to load pickle: out-of-band buffer (NEXT_BUFFER): the pickle was written with a buffer_callback and no buffers are supplied (at byte 0)"),
        (b"Pid\n.", "refusing to load pickle: persistent id (PERSID): objects stored outside the pickle are not supported (at byte 0)"),
        (b"NQ.", "refusing to load pickle: persistent id (BINPERSID): objects stored outside the pickle are not supported (at byte 1)"),
        (b"\x82\x07.", "refusing to load pickle: extension code 7 (EXT1): the copyreg extension registry is not supported (at byte 0)"),
        (b"cbuiltins\ndict\n.", "refusing to load pickle: a class or function ('builtins.dict') as a value is not supported (at byte 15)"),
        (b"NNR.", "bad pickle at byte 2 (REDUCE): the arguments must be a tuple, found a None"),
        (b"N)R.", "bad pickle at byte 2 (REDUCE): a None is not callable"),
        (b"cnumpy\nndarray\n)R.", "refusing to load pickle: calling numpy.ndarray directly is not supported (only through _reconstruct) (at byte 16)"),
        (b"\x8c\x02os\x8c\x06system\x93.", "refusing to load pickle: global 'os.system' is not allowed"),
    ];
    for (bytes, want) in cases {
        assert_eq!(err(bytes), *want, "{:?}", String::from_utf8_lossy(bytes));
    }
}

#[test]
fn allowed_numpy_globals_with_wrong_arguments_are_refused() {
    let cases = [
        (
            "frombuffer_size",
            "array data has 3 bytes but shape [1] of float32 needs 4",
        ),
        ("frombuffer_order", "the order must be 'C' or 'F'"),
        ("frombuffer_dtype", "expected a numpy.dtype, found a str"),
        (
            "reconstruct_size",
            "array data has 3 bytes but shape [5] of float32 needs 20",
        ),
        (
            "reconstruct_shape",
            "a shape must be a tuple of non-negative ints, found a tuple",
        ),
        (
            "reconstruct_state",
            "an ndarray state has 4 or 5 items, not 2",
        ),
        (
            "reconstruct_class",
            "_reconstruct of a class or function, not numpy.ndarray",
        ),
        (
            "reconstruct_no_build",
            "an ndarray that never received its state",
        ),
        (
            "scalar_object",
            "refusing to load pickle: object arrays (dtype 'O')",
        ),
        (
            "scalar_size",
            "array data has 3 bytes but shape [] of float64 needs 8",
        ),
        ("codecs_rot13", "encoding \"rot13\" is not supported"),
    ];
    for major in [1, 2] {
        for (name, want) in cases {
            let e = err(&read(&format!("bad_np{major}_{name}.pkl")));
            assert!(e.contains(want), "{name}: {e}");
        }
    }
}

// ----- limits -----

fn repeat(parts: &[(&[u8], usize)]) -> Vec<u8> {
    parts.iter().flat_map(|(b, n)| b.repeat(*n)).collect()
}

#[test]
fn nesting_is_bounded() {
    let limit = Limits::DEFAULT_MAX_DEPTH;
    // Marks.
    let e = pickle::load(&repeat(&[(b"(", limit + 1)])).unwrap_err();
    assert_eq!(
        e,
        PickleError::TooDeep {
            offset: limit,
            limit
        }
    );
    // Lists in lists, built with APPEND: refused when the tree is built.
    let deep = repeat(&[(b"]", 2000), (b"a", 1999), (b".", 1)]);
    let e = pickle::load(&deep).unwrap_err();
    assert!(matches!(e, PickleError::TooDeep { .. }), "{e}");
    assert!(e.to_string().contains("nesting deeper than 1000 levels"));
    // Tuples in tuples.
    let deep = repeat(&[(b"N", 1), (b"\x85", 5000), (b".", 1)]);
    assert!(matches!(
        pickle::load(&deep),
        Err(PickleError::TooDeep { .. })
    ));
    // Just inside the limit is fine, and so is dropping it.
    let ok = repeat(&[(b"]", limit), (b"a", limit - 1), (b".", 1)]);
    let mut v = &pickle::load(&ok).unwrap();
    let mut depth = 1;
    while let Value::List(items) = v {
        match items.first() {
            Some(x) => v = x,
            None => break,
        }
        depth += 1;
    }
    assert_eq!(depth, limit);
}

#[test]
fn a_small_pickle_that_expands_is_refused() {
    // A billion laughs: level k is a list of ten references to level k - 1.
    let mut p = b"\x80\x02]q\x00".to_vec();
    for _ in 0..30 {
        p.push(b'(');
        p.extend(b"h\x00".repeat(10));
        p.extend(b"lq\x00");
    }
    p.push(b'.');
    let t = std::time::Instant::now();
    let e = pickle::load(&p).unwrap_err();
    assert!(matches!(e, PickleError::TooLarge { .. }), "{e}");
    assert!(t.elapsed().as_secs() < 10);
    // The same, sharing 1 MB of bytes a thousand times.
    let mut p = b"\x80\x04B\x00\x00\x10\x00".to_vec();
    p.extend(vec![7u8; 1 << 20]);
    p.extend(b"\x94(");
    p.extend(b"h\x00".repeat(1000));
    p.extend(b"l.");
    let e = pickle::load(&p).unwrap_err();
    assert!(
        e.to_string()
            .starts_with("refusing to load pickle: a bytes object at byte"),
        "{e}"
    );
    // With room enough, it loads.
    let v = pickle::load_with(
        &p,
        Limits {
            max_bytes: 2 << 30,
            ..Limits::for_input(p.len())
        },
    );
    assert_eq!(v.unwrap().as_list().map(<[Value]>::len), Some(1000));
}

#[test]
fn limits_are_configurable() {
    let bytes = read("np2_big_p5.pkl");
    let small = Limits {
        max_bytes: 1 << 20,
        ..Limits::for_input(bytes.len())
    };
    let e = pickle::load_with(&bytes, small).unwrap_err();
    assert!(e.to_string().contains("decoding an array"), "{e}");
    assert!(e.to_string().contains("past the limit of 1048576"), "{e}");
    let memo = Limits {
        max_memo: 2,
        ..Limits::for_input(10)
    };
    let e = pickle::load_with(b"N\x94\x94q\x00\x94.", memo).unwrap_err();
    assert_eq!(
        e.to_string(),
        "refusing to load pickle: the memo at byte 5 would need 3 memo entries, past the limit of 2"
    );
    let depth = Limits {
        max_depth: 3,
        ..Limits::for_input(10)
    };
    assert!(pickle::load_with(b"]]]]aaa.", depth).is_err());
    assert!(pickle::load_with(b"]]]aa.", depth).is_ok());
}

#[test]
fn cycles_are_refused() {
    // l = []; l.append(l)
    let e = err(b"]q\x00h\x00a.");
    assert!(e.contains("reference cycle"), "{e}");
    // d = {}; d['x'] = [d]
    let e = err(b"}q\x00X\x01\x00\x00\x00x]h\x00as.");
    assert!(e.contains("reference cycle"), "{e}");
}

#[test]
fn dicts_and_sets_behave_as_in_python() {
    let s = |t: &str| Value::Str(t.into());
    // {'a': 1, 'b': 2, 'a': 3} -> {'a': 3, 'b': 2}
    let v =
        pickle::load(b"}(X\x01\x00\x00\x00aK\x01X\x01\x00\x00\x00bK\x02X\x01\x00\x00\x00aK\x03u.")
            .unwrap();
    assert_eq!(
        v,
        Value::Dict(vec![(s("a"), Value::Int(3)), (s("b"), Value::Int(2))])
    );
    // {1: 'x', True: 'y', 1.0: 'z'} -> {1: 'z'}
    let v = pickle::load(b"}(K\x01X\x01\x00\x00\x00x\x88X\x01\x00\x00\x00yG?\xf0\x00\x00\x00\x00\x00\x00X\x01\x00\x00\x00zu.").unwrap();
    assert_eq!(v, Value::Dict(vec![(Value::Int(1), s("z"))]));
    // {1, 1, 2, True}
    let v = pickle::load(b"\x8f(K\x01K\x01K\x02\x88\x90.").unwrap();
    assert_eq!(v, Value::Set(vec![Value::Int(1), Value::Int(2)]));
    let e = err(b"}(]K\x01u.");
    assert!(e.contains("unhashable type 'list'"), "{e}");
    // POP with nothing above the MARK pops the MARK, as pickle.py does.
    assert_eq!(pickle::load(b"(0N.").unwrap(), Value::None);
    assert_eq!(
        pickle::load(b"NI01\n\x86.").unwrap(),
        Value::Tuple(vec![Value::None, Value::Bool(true)])
    );
    // INST and OBJ with allowed classes.
    assert_eq!(
        pickle::load(b"(K\x01K\x02lp0\n(g0\nibuiltins\nset\n.").unwrap(),
        Value::Set(vec![Value::Int(1), Value::Int(2)])
    );
    assert_eq!(
        pickle::load(b"(ccollections\nOrderedDict\no.").unwrap(),
        Value::Dict(vec![])
    );
    // NEWOBJ_EX with no keyword arguments.
    assert_eq!(
        pickle::load(b"cbuiltins\nlist\n)}\x92.").unwrap(),
        Value::List(vec![])
    );
    assert!(err(b"cbuiltins\nlist\n)}K\x01K\x02s\x92.").contains("keyword arguments"));
}

#[test]
fn sniffing() {
    assert!(pickle::looks_like_pickle(b"\x80\x04\x95"));
    assert!(pickle::looks_like_pickle(b"(dp0\n"));
    assert!(!pickle::looks_like_pickle(b"\x80\x07"));
    assert!(!pickle::looks_like_pickle(b"\x89HDF\r\n\x1a\n"));
    assert!(!pickle::looks_like_pickle(b""));
}

// ----- mutation -----

#[derive(Debug, Clone)]
enum Edit {
    Flip(usize, u8),
    Set(usize, u8),
    Insert(usize, u8),
    Delete(usize),
    Truncate(usize),
}

fn edit() -> impl Strategy<Value = Edit> {
    prop_oneof![
        (any::<usize>(), 1..=255u8).prop_map(|(i, b)| Edit::Flip(i, b)),
        (any::<usize>(), any::<u8>()).prop_map(|(i, b)| Edit::Set(i, b)),
        (any::<usize>(), any::<u8>()).prop_map(|(i, b)| Edit::Insert(i, b)),
        any::<usize>().prop_map(Edit::Delete),
        any::<usize>().prop_map(Edit::Truncate),
    ]
}

fn apply(bytes: &mut Vec<u8>, edits: &[Edit]) {
    for e in edits {
        let n = bytes.len().max(1);
        match *e {
            Edit::Flip(i, b) => {
                if let Some(x) = bytes.get_mut(i % n) {
                    *x ^= b;
                }
            }
            Edit::Set(i, b) => {
                if let Some(x) = bytes.get_mut(i % n) {
                    *x = b;
                }
            }
            Edit::Insert(i, b) => bytes.insert(i % (bytes.len() + 1), b),
            Edit::Delete(i) => {
                if !bytes.is_empty() {
                    bytes.remove(i % n);
                }
            }
            Edit::Truncate(i) => bytes.truncate(i % n),
        }
    }
}

/// The opcodes that take lengths, where a mutation is most likely to find something.
fn interesting_byte() -> impl Strategy<Value = u8> {
    prop_oneof![
        any::<u8>(),
        prop::sample::select(vec![
            b'(', b'.', b'0', b'1', b'2', b'a', b'b', b'e', b'h', b'q', b'R', b's', b't', b'u',
            0x85, 0x86, 0x87, 0x8c, 0x8d, 0x8e, 0x93, 0x94, 0x95, 0x96, 0xff, 0x7f, 0x80, 0x00
        ]),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 1500, .. ProptestConfig::default() })]

    #[test]
    fn mutated_fixtures_never_panic(
        file in prop::sample::select(small_fixture_names()),
        edits in prop::collection::vec(edit(), 1..8),
    ) {
        let mut bytes = read(&file);
        apply(&mut bytes, &edits);
        let t = std::time::Instant::now();
        let _ = pickle::load(&bytes);
        prop_assert!(t.elapsed().as_secs() < 5, "{file}: {edits:?} took {:?}", t.elapsed());
    }

    #[test]
    fn fixtures_with_opcodes_spliced_in_never_panic(
        file in prop::sample::select(small_fixture_names()),
        at in any::<usize>(),
        splice in prop::collection::vec(interesting_byte(), 1..24),
    ) {
        let mut bytes = read(&file);
        let at = at % (bytes.len() + 1);
        bytes.splice(at..at, splice);
        let _ = pickle::load(&bytes);
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 48, .. ProptestConfig::default() })]

    #[test]
    fn the_big_fixture_mutated_never_panics(
        file in prop::sample::select(vec!["np1_big_p4.pkl", "np2_big_p5.pkl"]),
        // Mostly in the header and the tail, where the structure is.
        edits in prop::collection::vec(
            prop_oneof![(0..2048usize, any::<u8>()), (3_144_000..3_146_636usize, any::<u8>())],
            1..4,
        ),
    ) {
        let mut bytes = read(file);
        for (i, b) in edits {
            if let Some(x) = bytes.get_mut(i) {
                *x = b;
            }
        }
        let _ = pickle::load(&bytes);
    }
}

#[test]
fn deep_trees_display_shortened() {
    let limit = Limits::DEFAULT_MAX_DEPTH;
    let v = pickle::load(&repeat(&[(b"]", limit), (b"a", limit - 1), (b".", 1)])).unwrap();
    let shown = v.to_string();
    assert!(
        shown.starts_with("[[[[") && shown.contains("[...]"),
        "{shown}"
    );
    assert!(shown.len() < 100);
    let clone = v.clone();
    assert_eq!(clone, v);
}

/// `cargo test --test pickle -- --ignored --nocapture bench` (best with
/// `CARGO_PROFILE_DEV_OPT_LEVEL=3`): the 3 MB episode loaded here and by Python's
/// `pickle.loads` (with the NumPy of `.venv`, or `$PYTHON`), best of 20 each, and the ratio.
#[test]
#[ignore]
fn bench_big_load_against_python() {
    for (file, python) in [
        ("np1_big_p4.pkl", ".venv-np1/bin/python"),
        ("np2_big_p5.pkl", ".venv/bin/python"),
    ] {
        let path = dir().join(file);
        let bytes = read(file);
        let mut best = f64::INFINITY;
        for _ in 0..20 {
            let t = std::time::Instant::now();
            let v = pickle::load(&bytes).unwrap();
            best = best.min(t.elapsed().as_secs_f64());
            drop(v);
        }
        let root = Path::new(env!("CARGO_MANIFEST_DIR"));
        let python = std::env::var("PYTHON").unwrap_or_else(|_| {
            let p = root.join(python);
            // Worktrees share the main checkout's venvs.
            if p.exists() {
                p
            } else {
                root.join("..").join("main").join(python)
            }
            .display()
            .to_string()
        });
        let script = "import pickle, sys, time\n\
                      data = open(sys.argv[1], 'rb').read()\n\
                      best = min((lambda t: (pickle.loads(data), time.perf_counter() - t)[1])(time.perf_counter()) for _ in range(20))\n\
                      print(best)";
        let out = std::process::Command::new(&python)
            .args(["-c", script, path.to_str().unwrap()])
            .output();
        let py = out
            .ok()
            .filter(|o| o.status.success())
            .and_then(|o| String::from_utf8(o.stdout).ok())
            .and_then(|s| s.trim().parse::<f64>().ok());
        match py {
            Some(py) => eprintln!(
                "{file} ({} bytes): attnscope {:.2} ms, Python pickle.loads {:.2} ms: {:.2}x Python's time",
                bytes.len(),
                best * 1e3,
                py * 1e3,
                best / py
            ),
            None => eprintln!(
                "{file}: attnscope {:.2} ms (no Python with NumPy at {python})",
                best * 1e3
            ),
        }
    }
}

#[test]
fn values_can_cross_threads() {
    fn send_sync<T: Send + Sync>() {}
    send_sync::<Value>();
    send_sync::<PickleError>();
}

#[test]
fn every_protocol_and_both_numpy_majors_give_the_same_tree() {
    // Debug strings, so that NaN compares equal to NaN.
    for fixture in [
        "episode",
        "dtypes",
        "layouts",
        "scalars",
        "strings",
        "containers",
    ] {
        let mut trees = Vec::new();
        for major in [1, 2] {
            for p in 0..=5 {
                let file = format!("np{major}_{fixture}_p{p}.pkl");
                trees.push((
                    file.clone(),
                    format!("{:?}", pickle::load(&read(&file)).unwrap()),
                ));
            }
        }
        let (first, want) = &trees[0];
        for (file, got) in &trees[1..] {
            assert!(got == want, "{file} differs from {first}");
        }
    }
}
