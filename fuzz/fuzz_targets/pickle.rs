//! Any bytes through the pickle machine: it must return, without panicking, within its
//! memory bound; whatever it returns must be usable.
#![no_main]

#[path = "../../src/episode/pickle/mod.rs"]
#[allow(dead_code, unused_imports)]
mod pickle;

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let limits = pickle::Limits {
        max_bytes: 64 << 20,
        ..pickle::Limits::for_input(data.len())
    };
    match pickle::load_with(data, limits) {
        Ok(v) => exercise(&v),
        Err(e) => {
            let _ = e.to_string();
        }
    }
});

/// Every accessor on every node.
fn exercise(v: &pickle::Value) {
    let _ = v.to_string();
    let mut todo = vec![v];
    while let Some(v) = todo.pop() {
        let _ = (
            v.as_str(),
            v.as_i64(),
            v.as_f64(),
            v.get("format"),
            v.as_str_list(),
        );
        match v {
            pickle::Value::List(items)
            | pickle::Value::Tuple(items)
            | pickle::Value::Set(items) => todo.extend(items),
            pickle::Value::Dict(entries) => {
                for (k, x) in entries {
                    todo.push(k);
                    todo.push(x);
                }
            }
            pickle::Value::Array(a) => {
                let _ = (a.to_f64(), a.to_u8(), a.to_i64(), a.to_strings());
                let _ = (a.to_f64_at(0), a.to_u8_at(1), a.view::<f32>());
            }
            _ => {}
        }
    }
}
