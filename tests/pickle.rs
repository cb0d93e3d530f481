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
        for n in 0..bytes.len() {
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
        (b"NNa.", "bad pickle at byte 2 (APPEND): cannot append to a Nonx"),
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
        (b"NNR.", "bad pickle at byte 2 (REDUCE): the arguments are a None, not a tuple"),
        (b"N)R.", "bad pickle at byte 2 (REDUCE): a None is not callable"),
        (b"cnumpy\nndarray\n)R.", "refusing to load pickle: calling numpy.ndarray directly is not supported (only through _reconstruct) (at byte 16)"),
        (b"\x8c\x02os\x8c\x06system\x93.", "refusing to load pickle: global 'os.system' is not allowed"),
    ];
    for (bytes, want) in cases {
        assert_eq!(err(bytes), *want, "{:?}", String::from_utf8_lossy(bytes));
    }
}
