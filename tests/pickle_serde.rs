//! Differential test of the pickle machine against a second, independent writer: random trees
//! of builtin values, pickled by serde-pickle (protocols 2 and 3), decode to the same tree.

use std::collections::BTreeMap;

use attnscope::episode::pickle::{self, Value};
use proptest::prelude::*;
use serde_pickle::{HashableValue as HV, SerOptions, Value as SV};

fn leaf() -> impl Strategy<Value = SV> {
    prop_oneof![
        Just(SV::None),
        any::<bool>().prop_map(SV::Bool),
        any::<i64>().prop_map(SV::I64),
        any::<f64>()
            .prop_filter("NaN never equals itself", |f| !f.is_nan())
            .prop_map(SV::F64),
        ".{0,12}".prop_map(SV::String),
        proptest::collection::vec(any::<u8>(), 0..16).prop_map(SV::Bytes),
    ]
}

fn tree() -> impl Strategy<Value = SV> {
    leaf().prop_recursive(4, 48, 6, |inner| {
        prop_oneof![
            proptest::collection::vec(inner.clone(), 0..6).prop_map(SV::List),
            proptest::collection::vec(inner.clone(), 0..6).prop_map(SV::Tuple),
            proptest::collection::btree_map("[a-z]{1,6}", inner, 0..6).prop_map(|m| {
                SV::Dict(m.into_iter().map(|(k, v)| (HV::String(k), v)).collect::<BTreeMap<_, _>>())
            }),
        ]
    })
}

/// Whether our decoded value is the serde-pickle value.
fn same(ours: &Value, theirs: &SV) -> bool {
    match (ours, theirs) {
        (Value::None, SV::None) => true,
        (Value::Bool(a), SV::Bool(b)) => a == b,
        (Value::Int(a), SV::I64(b)) => a == b,
        (Value::Float(a), SV::F64(b)) => a.to_bits() == b.to_bits(),
        (Value::Str(a), SV::String(b)) => a == b,
        (Value::Bytes(a), SV::Bytes(b)) => a == b,
        (Value::List(a), SV::List(b)) | (Value::Tuple(a), SV::Tuple(b)) => {
            a.len() == b.len() && a.iter().zip(b).all(|(x, y)| same(x, y))
        }
        (Value::Dict(a), SV::Dict(b)) => {
            a.len() == b.len()
                && b.iter().all(|(k, v)| {
                    let HV::String(k) = k else { return false };
                    ours.get(k).is_some_and(|x| same(x, v))
                })
        }
        _ => false,
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, .. ProptestConfig::default() })]

    #[test]
    fn serde_pickle_trees_decode_the_same(v in tree(), v2 in any::<bool>()) {
        let opts = if v2 { SerOptions::new().proto_v2() } else { SerOptions::new() };
        let bytes = serde_pickle::value_to_vec(&v, opts).unwrap();
        let ours = pickle::load(&bytes).unwrap();
        prop_assert!(same(&ours, &v), "ours {ours:?}\ntheirs {v:?}");
    }
}
