//! Properties of the relevancy core on random inputs (proptest).
//!
//! - the row path equals that row of the full matrix, for every method, head weighting,
//!   fusion, start layer and layer (single-stream and encoder-decoder);
//! - causal (lower-triangular) attention and gradients give lower-triangular R;
//! - with one head, mean, gradnorm and max are the same;
//! - rollout and grad-rollout rows sum to 1;
//! - all-negative gradients give R = I (chefer), and R_de = 0 for encoder-decoder models;
//! - no NaN or Inf ever comes out for finite inputs, zero rows and negative values included.

use attnscope::relevancy::{self, bimodal, EncDec, Fusion, Heads, Method, Params};
use ndarray::{Array2, Array3, Array4};
use proptest::prelude::*;

/// One single-stream step: attention `[L, H, N, N]`, gradient of the same shape.
#[derive(Debug, Clone)]
struct Step {
    a: Array4<f64>,
    g: Array4<f64>,
}

/// Random values with exact zeros (about one in four) and some whole zero rows.
fn values(len: usize, lo: f64, hi: f64) -> impl Strategy<Value = Vec<f64>> {
    prop::collection::vec((lo..hi, 0u8..8), len).prop_map(|v| {
        v.into_iter()
            .map(|(x, k)| if k < 2 { 0.0 } else { x })
            .collect()
    })
}

fn zero_rows(a: &mut Array4<f64>, rows: &[bool]) {
    let (l, h, n, _) = a.dim();
    let mut k = 0;
    for li in 0..l {
        for hi in 0..h {
            for r in 0..n {
                if rows.get(k).copied().unwrap_or(false) {
                    a.slice_mut(ndarray::s![li, hi, r, ..]).fill(0.0);
                }
                k += 1;
            }
        }
    }
}

/// Attention in [0, 1) (optionally row-normalised like a softmax), gradients in [-2, 2).
fn step(max_l: usize, max_h: usize, max_n: usize) -> impl Strategy<Value = Step> {
    (0..=max_l, 1..=max_h, 1..=max_n)
        .prop_flat_map(|(l, h, n)| {
            let len = l * h * n * n;
            (
                Just((l, h, n)),
                values(len, 0.0, 1.0),
                values(len, -2.0, 2.0),
                prop::collection::vec(prop::bool::weighted(0.15), l * h * n),
                any::<bool>(),
            )
        })
        .prop_map(|((l, h, n), a, g, rows, softmax)| {
            let mut a = Array4::from_shape_vec((l, h, n, n), a).unwrap();
            let g = Array4::from_shape_vec((l, h, n, n), g).unwrap();
            zero_rows(&mut a, &rows);
            if softmax {
                for mut row in a.rows_mut() {
                    let s: f64 = row.sum();
                    if s > 0.0 {
                        row /= s;
                    }
                }
            }
            Step { a, g }
        })
}

fn all_params(layers: usize) -> Vec<Params> {
    let mut v = vec![];
    let l = layers as i64;
    let starts: Vec<i64> = (0..l.max(1)).chain(-l..0).collect();
    let one: Vec<i64> = (0..l).chain(-l..0).collect();
    for method in Method::ALL {
        for heads in Heads::ALL {
            for fusion in Fusion::ALL {
                let (ss, ls): (&[i64], &[i64]) = match method {
                    Method::Raw | Method::GradCam => (&[0], &one),
                    _ => (&starts, &[-1]),
                };
                for &start_layer in ss {
                    for &layer in ls {
                        v.push(Params {
                            method,
                            heads,
                            fusion,
                            start_layer,
                            layer,
                        });
                    }
                }
            }
        }
    }
    v
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-10 * a.abs().max(b.abs()) + 1e-12
}

fn full(s: &Step, p: &Params) -> Array2<f64> {
    relevancy::self_attn_full(s.a.view(), Some(s.g.view()), p)
        .unwrap_or_else(|e| panic!("{p:?}: {e}"))
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(96))]

    #[test]
    fn row_path_equals_full_row(s in step(3, 3, 6)) {
        let n = s.a.dim().2;
        for p in all_params(s.a.dim().0) {
            let m = full(&s, &p);
            for i in 0..n {
                let r = relevancy::self_attn_row(s.a.view(), Some(s.g.view()), &p, i).unwrap();
                for j in 0..n {
                    prop_assert!(close(r[j], m[[i, j]]), "{:?} row {} col {}: {} vs {}", p, i, j, r[j], m[[i, j]]);
                }
            }
        }
    }

    #[test]
    fn causal_attention_gives_lower_triangular_r(mut s in step(3, 3, 6)) {
        let n = s.a.dim().2;
        for ((_, _, i, j), x) in s.a.indexed_iter_mut() { if j > i { *x = 0.0; } }
        for ((_, _, i, j), x) in s.g.indexed_iter_mut() { if j > i { *x = 0.0; } }
        for p in all_params(s.a.dim().0) {
            let m = full(&s, &p);
            for i in 0..n {
                for j in i + 1..n {
                    prop_assert_eq!(m[[i, j]], 0.0, "{:?} at ({}, {})", p, i, j);
                }
            }
        }
    }

    #[test]
    fn one_head_makes_the_weightings_equal(s in step(3, 1, 6)) {
        let base = Params::default();
        let mean = full(&s, &base);
        for heads in [Heads::GradNorm, Heads::Max] {
            let other = full(&s, &Params { heads, ..base });
            for (a, b) in mean.iter().zip(other.iter()) {
                prop_assert!(close(*a, *b), "{:?}: {} vs {}", heads, a, b);
            }
        }
    }

    #[test]
    fn rollout_rows_sum_to_one(s in step(3, 3, 6)) {
        for p in all_params(s.a.dim().0) {
            if !matches!(p.method, Method::Rollout | Method::GradRollout) { continue; }
            let m = full(&s, &p);
            for row in m.rows() {
                prop_assert!((row.sum() - 1.0).abs() < 1e-12, "{:?}: {}", p, row.sum());
            }
        }
    }

    #[test]
    fn negative_gradients_give_identity(mut s in step(3, 3, 6)) {
        s.g.mapv_inplace(|x| -x.abs() - 1e-3);
        let n = s.a.dim().2;
        for heads in Heads::ALL {
            for k in [0, -1] {
                if k == -1 && s.a.dim().0 == 0 { continue; }
                let m = full(&s, &Params { heads, start_layer: k, ..Params::default() });
                prop_assert_eq!(&m, &Array2::<f64>::eye(n));
            }
        }
    }

    #[test]
    fn finite_inputs_never_give_nan(
        (l, h, n) in (0..=3usize, 1..=3usize, 1..=5usize),
        seed in any::<u64>(),
    ) {
        // Arbitrary signs, zero rows: every method returns a finite result.
        let mut x = seed | 1;
        let mut next = || {
            x ^= x << 13; x ^= x >> 7; x ^= x << 17;
            let u = (x >> 11) as f64 / (1u64 << 53) as f64;
            if u < 0.25 { 0.0 } else { 6.0 * u - 3.0 }
        };
        let mut a = Array4::from_shape_simple_fn((l, h, n, n), &mut next);
        let g = Array4::from_shape_simple_fn((l, h, n, n), &mut next);
        if n > 1 && l > 0 { a.slice_mut(ndarray::s![.., .., 0, ..]).fill(0.0); }
        let s = Step { a, g };
        for p in all_params(l) {
            let m = full(&s, &p);
            prop_assert!(m.iter().all(|v| v.is_finite()), "{:?}", p);
            for i in 0..n {
                let r = relevancy::self_attn_row(s.a.view(), Some(s.g.view()), &p, i).unwrap();
                prop_assert!(r.iter().all(|v| v.is_finite()), "{:?}", p);
            }
        }
    }
}

/// One encoder-decoder step.
#[derive(Debug, Clone)]
struct EdStep {
    a: [Array4<f64>; 3],
    g: [Array4<f64>; 3],
}

impl EdStep {
    fn views(t: &[Array4<f64>; 3]) -> EncDec<'_> {
        EncDec {
            encoder: t[0].view(),
            decoder: t[1].view(),
            cross: t[2].view(),
        }
    }
}

/// One bi-modal block's tensors: (kind, attention, gradient, second attention, its gradient).
type BiMods = (u8, Array3<f64>, Array3<f64>, Array3<f64>, Array3<f64>);

fn ed_step() -> impl Strategy<Value = EdStep> {
    (0..=2usize, 0..=3usize, 1..=3usize, 1..=5usize, 1..=4usize)
        .prop_flat_map(|(le, ld, h, n, q)| {
            let sizes = [le * h * n * n, ld * h * q * q, ld * h * q * n];
            (
                Just((le, ld, h, n, q)),
                sizes.map(|k| values(k, 0.0, 1.0)),
                sizes.map(|k| values(k, -2.0, 2.0)),
            )
        })
        .prop_map(|((le, ld, h, n, q), a, g)| {
            let shapes = [(le, h, n, n), (ld, h, q, q), (ld, h, q, n)];
            let mk = |v: [Vec<f64>; 3]| {
                let [x, y, z] = v;
                [
                    Array4::from_shape_vec(shapes[0], x).unwrap(),
                    Array4::from_shape_vec(shapes[1], y).unwrap(),
                    Array4::from_shape_vec(shapes[2], z).unwrap(),
                ]
            };
            EdStep { a: mk(a), g: mk(g) }
        })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(96))]

    #[test]
    fn encdec_row_path_equals_full_row(s in ed_step()) {
        let (attn, grad) = (EdStep::views(&s.a), EdStep::views(&s.g));
        let ld = s.a[1].dim().0;
        let q = s.a[1].dim().2;
        for p in all_params(ld) {
            let needs_layer = !matches!(p.method, Method::Chefer | Method::GradSam);
            let m = relevancy::encdec_full(&attn, Some(&grad), &p);
            if ld == 0 && needs_layer {
                prop_assert!(m.is_err());
                continue;
            }
            let m = m.unwrap_or_else(|e| panic!("{p:?}: {e}"));
            prop_assert!(m.iter().all(|v| v.is_finite()));
            for i in 0..q {
                let r = relevancy::encdec_row(&attn, Some(&grad), &p, i).unwrap();
                for j in 0..m.ncols() {
                    prop_assert!(close(r[j], m[[i, j]]), "{:?} row {} col {}: {} vs {}", p, i, j, r[j], m[[i, j]]);
                }
            }
        }
    }

    #[test]
    fn encdec_negative_gradients_give_zero(mut s in ed_step()) {
        for g in s.g.iter_mut() { g.mapv_inplace(|x| -x.abs() - 1e-3); }
        let (attn, grad) = (EdStep::views(&s.a), EdStep::views(&s.g));
        for heads in Heads::ALL {
            let m = relevancy::encdec_full(&attn, Some(&grad), &Params { heads, ..Params::default() }).unwrap();
            prop_assert!(m.iter().all(|&v| v == 0.0));
        }
    }

    #[test]
    fn bimodal_is_finite_and_needs_co_attention_to_mix(
        (t, i, h) in (1..=4usize, 1..=4usize, 1..=2usize),
        seed in any::<u64>(),
        kinds in prop::collection::vec(0u8..4, 0..6),
    ) {
        let mut x = seed | 1;
        let mut next = || {
            x ^= x << 13; x ^= x >> 7; x ^= x << 17;
            let u = (x >> 11) as f64 / (1u64 << 53) as f64;
            if u < 0.25 { 0.0 } else { 4.0 * u - 2.0 }
        };
        let mut mods: Vec<BiMods> = vec![];
        for &k in &kinds {
            let (q1, k1, q2, k2) = match k { 0 => (t, t, 1, 1), 1 => (i, i, 1, 1), _ => (t, i, i, t) };
            let a1 = Array3::from_shape_simple_fn((h, q1, k1), &mut next).mapv(f64::abs);
            let g1 = Array3::from_shape_simple_fn((h, q1, k1), &mut next);
            let a2 = Array3::from_shape_simple_fn((h, q2, k2), &mut next).mapv(f64::abs);
            let g2 = Array3::from_shape_simple_fn((h, q2, k2), &mut next);
            mods.push((k, a1, g1, a2, g2));
        }
        let blocks: Vec<bimodal::Block> = mods.iter().map(|(k, a1, g1, a2, g2)| {
            let m1 = bimodal::Attention { attn: a1.view(), grad: g1.view() };
            let m2 = bimodal::Attention { attn: a2.view(), grad: g2.view() };
            match k {
                0 => bimodal::Block::SelfT(m1),
                1 => bimodal::Block::SelfI(m1),
                2 => bimodal::Block::Co { ti: Some(m1), it: Some(m2) },
                _ => bimodal::Block::Co { ti: Some(m1), it: None },
            }
        }).collect();
        for heads in Heads::ALL {
            let r = bimodal::relevancy(t, i, &blocks, heads).unwrap();
            for m in [&r.tt, &r.ti, &r.it, &r.ii] {
                prop_assert!(m.iter().all(|v| v.is_finite()));
            }
            if kinds.iter().all(|&k| k < 2) {
                prop_assert!(r.ti.iter().all(|&v| v == 0.0));
                prop_assert!(r.it.iter().all(|&v| v == 0.0));
            }
            // R ≥ I on the diagonal streams: relevancy only accumulates.
            for k in 0..t { prop_assert!(r.tt[[k, k]] >= 1.0); }
            for k in 0..i { prop_assert!(r.ii[[k, k]] >= 1.0); }
        }
    }
}

/// The first non-finite value in (tensor, layer, head) order, attention before gradient.
fn first_bad(s: &Step, with_grad: bool) -> Option<(&'static str, usize, usize)> {
    let scan = |t: &Array4<f64>, name: &'static str| {
        t.indexed_iter()
            .find(|(_, v)| !v.is_finite())
            .map(|((l, h, _, _), _)| (name, l, h))
    };
    scan(&s.a, "attn").or_else(|| if with_grad { scan(&s.g, "grad") } else { None })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(96))]

    /// A NaN or Inf anywhere (rows and layers a method does not use included) is refused, and
    /// the error names the first one, for the full and the row path of every method.
    #[test]
    fn any_non_finite_value_is_refused(
        mut s in step(3, 3, 5).prop_filter("layers", |s| s.a.dim().0 > 0),
        spots in prop::collection::vec((any::<bool>(), any::<prop::sample::Index>(), 0u8..3), 1..3),
    ) {
        for (in_grad, idx, kind) in spots {
            let v = [f64::NAN, f64::INFINITY, f64::NEG_INFINITY][kind as usize];
            let t = if in_grad { &mut s.g } else { &mut s.a };
            let k = idx.index(t.len());
            *t.iter_mut().nth(k).unwrap() = v;
        }
        let n = s.a.dim().2;
        for p in all_params(s.a.dim().0) {
            let want = first_bad(&s, p.method.needs_grad());
            let full = relevancy::self_attn_full(s.a.view(), Some(s.g.view()), &p);
            let rows: Vec<_> = (0..n)
                .map(|i| relevancy::self_attn_row(s.a.view(), Some(s.g.view()), &p, i))
                .collect();
            match want {
                None => {
                    prop_assert!(full.is_ok(), "{:?}: {:?}", p, full);
                    for r in &rows { prop_assert!(r.is_ok()); }
                }
                Some((tensor, layer, head)) => {
                    let errs = std::iter::once(full.err()).chain(rows.into_iter().map(|r| r.err()));
                    for e in errs {
                        match e {
                            Some(relevancy::RelevancyError::NonFinite { tensor: t, layer: l, head: h, .. }) => {
                                prop_assert_eq!((t.as_str(), l, h), (tensor, layer, head), "{:?}", p);
                            }
                            other => prop_assert!(false, "{:?}: {:?}", p, other),
                        }
                    }
                }
            }
        }
    }
}

/// Big steps (past the cache threshold) are checked row by row as the chefer paths read
/// them: the rows and layers they skip still count, and the error is the first in order.
#[test]
fn big_steps_check_every_value_too() {
    let (l, h, n) = (3, 2, 160); // 153 600 values per tensor
    let mut x = 12345u64;
    let mut next = || {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        (x >> 11) as f64 / (1u64 << 53) as f64
    };
    let a = Array4::from_shape_simple_fn((l, h, n, n), &mut next);
    let g = Array4::from_shape_simple_fn((l, h, n, n), || next() - 0.5);
    let readout = n - 1;
    // (where: in the gradient?, index), and the error expected: (tensor, layer, head).
    type Spot<'a> = (&'a [(bool, [usize; 4])], (&'a str, usize, usize));
    let spots: &[Spot] = &[
        // A row of the last layer the row path never fuses.
        (&[(false, [2, 1, 3, 7])], ("attn", 2, 1)),
        // A layer before the start layer.
        (&[(true, [0, 0, 5, 5])], ("grad", 0, 0)),
        // Two: the row path meets layer 2 first, but layer 1 comes first in order.
        (
            &[(false, [2, 0, readout, 0]), (false, [1, 1, 9, 9])],
            ("attn", 1, 1),
        ),
        // Attention before gradient, whatever the layers.
        (
            &[(true, [0, 0, 0, 0]), (false, [2, 1, 0, 0])],
            ("attn", 2, 1),
        ),
    ];
    for (bad, want) in spots {
        let (mut a, mut g) = (a.clone(), g.clone());
        for &(in_grad, idx) in bad.iter() {
            if in_grad {
                g[idx] = f64::NAN;
            } else {
                a[idx] = f64::INFINITY;
            }
        }
        for heads in Heads::ALL {
            for start_layer in [0, 1, -1] {
                let p = Params {
                    heads,
                    start_layer,
                    ..Params::default()
                };
                let errs = [
                    relevancy::self_attn_full(a.view(), Some(g.view()), &p).err(),
                    relevancy::self_attn_row(a.view(), Some(g.view()), &p, readout).err(),
                    relevancy::self_attn_row(a.view(), Some(g.view()), &p, 0).err(),
                ];
                for e in errs {
                    match e {
                        Some(relevancy::RelevancyError::NonFinite {
                            tensor,
                            layer,
                            head,
                            ..
                        }) => assert_eq!((tensor.as_str(), layer, head), *want, "{p:?}"),
                        other => panic!("{p:?}: {other:?}"),
                    }
                }
            }
        }
    }
    // Finite values whose products overflow: refused as an overflow, not blamed on an input.
    let huge = a.mapv(|v| v * 1e300);
    for heads in Heads::ALL {
        let p = Params {
            heads,
            ..Params::default()
        };
        for e in [
            relevancy::self_attn_full(huge.view(), Some(huge.view()), &p).err(),
            relevancy::self_attn_row(huge.view(), Some(huge.view()), &p, readout).err(),
        ] {
            match e {
                Some(relevancy::RelevancyError::NonFinite { tensor, .. }) => {
                    assert!(tensor.starts_with("result"), "{tensor}")
                }
                other => panic!("{p:?}: {other:?}"),
            }
        }
    }
    // And clean, the big step (checked as it is read, head by head) agrees with a plain
    // ndarray transcription of the rule, full and row, for every head weighting.
    for heads in Heads::ALL {
        for start_layer in [0i64, 1] {
            let p = Params {
                heads,
                start_layer,
                ..Params::default()
            };
            let mut want = Array2::<f64>::eye(n);
            for li in start_layer as usize..l {
                let pos = (&a.slice(ndarray::s![li, .., .., ..])
                    * &g.slice(ndarray::s![li, .., .., ..]))
                    .mapv(|x| x.max(0.0));
                let abar = match heads {
                    Heads::Mean => pos.mean_axis(ndarray::Axis(0)).unwrap(),
                    Heads::Max => {
                        pos.fold_axis(ndarray::Axis(0), 0.0f64, |&m: &f64, &x: &f64| m.max(x))
                    }
                    Heads::GradNorm => {
                        let gl = g.slice(ndarray::s![li, .., .., ..]);
                        let norms: Vec<f64> = (0..h)
                            .map(|hh| {
                                gl.slice(ndarray::s![hh, .., ..])
                                    .mapv(|x| x * x)
                                    .sum()
                                    .sqrt()
                            })
                            .collect();
                        let total: f64 = norms.iter().sum();
                        let mut acc = Array2::<f64>::zeros((n, n));
                        for (hh, w) in norms.iter().enumerate() {
                            acc.scaled_add(w / total, &pos.slice(ndarray::s![hh, .., ..]));
                        }
                        acc
                    }
                };
                want = &want + &abar.dot(&want);
            }
            let m = relevancy::self_attn_full(a.view(), Some(g.view()), &p).unwrap();
            for (x, y) in m.iter().zip(want.iter()) {
                assert!(close(*x, *y), "{p:?}: {x} vs {y}");
            }
            for i in [0, 77, readout] {
                let r = relevancy::self_attn_row(a.view(), Some(g.view()), &p, i).unwrap();
                for j in 0..n {
                    assert!(close(r[j], want[[i, j]]), "{p:?} row {i}");
                }
            }
        }
    }
}

/// A step big enough for the row path's threads (2^19 attention values): every thread count
/// and vector extension gives the bits of the default call, and that row of the full matrix.
#[test]
fn threads_and_vector_extensions_do_not_change_the_row() {
    use relevancy::{Exec, SimdLevel};
    let (l, h, n) = (4, 8, 128);
    let mut x: u64 = 0x2545_F491_4F6C_DD1D;
    let mut next = move || {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        (x >> 11) as f64 / (1u64 << 53) as f64
    };
    let mut a = Array4::from_shape_simple_fn((l, h, n, n), || (2.0 * next()).exp());
    for mut row in a.rows_mut() {
        let s = row.sum();
        row /= s;
    }
    let g = Array4::from_shape_simple_fn((l, h, n, n), || 2.0 * next() - 1.0);
    for heads in [Heads::Mean, Heads::GradNorm, Heads::Max] {
        let p = Params {
            heads,
            ..Params::default()
        };
        let base = relevancy::self_attn_row(a.view(), Some(g.view()), &p, n - 1).unwrap();
        let full = relevancy::self_attn_full(a.view(), Some(g.view()), &p).unwrap();
        for (b, f) in base.iter().zip(full.row(n - 1)) {
            assert!(
                (b - f).abs() <= 1e-12 * f.abs().max(1.0),
                "{heads:?}: {b} vs {f}"
            );
        }
        for threads in [1, 2, 3, 8] {
            for simd in SimdLevel::available() {
                let exec = Exec { threads, simd };
                let r = relevancy::self_attn_row_with(a.view(), Some(g.view()), &p, n - 1, exec)
                    .unwrap();
                assert_eq!(r, base, "{exec:?} {heads:?}");
            }
        }
    }
    // A NaN is found on any thread.
    let mut bad = g.clone();
    bad[[2, 7, 100, 3]] = f64::NAN;
    let exec = Exec {
        threads: 2,
        simd: SimdLevel::best(),
    };
    let e = relevancy::self_attn_row_with(a.view(), Some(bad.view()), &Params::default(), 0, exec)
        .unwrap_err();
    assert!(
        e.to_string().contains("grad") && e.to_string().contains("layer 2"),
        "{e}"
    );
}
