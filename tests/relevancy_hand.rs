//! Hand-worked cases for every method and head weighting (N ≤ 4, L ≤ 2, H ≤ 2), the working in
//! the comments, plus the error and edge cases of the core's contract.

use attnscope::relevancy::{self, bimodal, EncDec, Fusion, Heads, Method, Params, RelevancyError};
use ndarray::{array, s, Array2, Array3, Array4, ArrayView2};

fn p(method: Method) -> Params {
    Params {
        method,
        ..Params::default()
    }
}

fn assert_close(got: ArrayView2<f64>, want: &Array2<f64>) {
    assert_eq!(got.dim(), want.dim());
    for (g, w) in got.iter().zip(want.iter()) {
        assert!((g - w).abs() < 1e-12, "got\n{got}\nwant\n{want}");
    }
}

/// Checks the full matrix and every row of the row path against `want`.
fn check_self(a: &Array4<f64>, g: &Array4<f64>, params: Params, want: Array2<f64>) {
    let full = relevancy::self_attn_full(a.view(), Some(g.view()), &params).unwrap();
    assert_close(full.view(), &want);
    for i in 0..want.nrows() {
        let row = relevancy::self_attn_row(a.view(), Some(g.view()), &params, i).unwrap();
        assert_close(
            row.view().insert_axis(ndarray::Axis(0)),
            &want.slice(s![i..i + 1, ..]).to_owned(),
        );
    }
}

/// The single-stream case: L = 2, H = 2, N = 2.
///
/// Layer 0:  A_0 = [[1, 0], [.5, .5]]   G_0 = [[2, 1], [-2, 0]]   G⊙A = [[2, 0], [-1, 0]]
///           A_1 = [[.5, .5], [.25, .75]] G_1 = [[0, 2], [4, -4]] G⊙A = [[0, 1], [1, -3]]
/// Layer 1:  A_0 = [[.5, .5], [0, 1]]   G_0 = [[2, 0], [2, 2]]    G⊙A = [[1, 0], [0, 2]]
///           A_1 = [[1, 0], [.5, .5]]   G_1 = [[0, 0], [2, -2]]   G⊙A = [[0, 0], [1, -1]]
fn case() -> (Array4<f64>, Array4<f64>) {
    let a = Array4::from_shape_vec(
        (2, 2, 2, 2),
        vec![
            1.0, 0.0, 0.5, 0.5, /**/ 0.5, 0.5, 0.25, 0.75, //
            0.5, 0.5, 0.0, 1.0, /**/ 1.0, 0.0, 0.5, 0.5,
        ],
    )
    .unwrap();
    let g = Array4::from_shape_vec(
        (2, 2, 2, 2),
        vec![
            2.0, 1.0, -2.0, 0.0, /**/ 0.0, 2.0, 4.0, -4.0, //
            2.0, 0.0, 2.0, 2.0, /**/ 0.0, 0.0, 2.0, -2.0,
        ],
    )
    .unwrap();
    (a, g)
}

/// The first layer alone (L = 1).
fn layer0() -> (Array4<f64>, Array4<f64>) {
    let (a, g) = case();
    (
        a.slice(s![0..1, .., .., ..]).to_owned(),
        g.slice(s![0..1, .., .., ..]).to_owned(),
    )
}

#[test]
fn chefer_mean_two_layers() {
    // Layer 0, clamp per head then mean: ([[2,0],[0,0]] + [[0,1],[1,0]]) / 2 = [[1,.5],[.5,0]].
    // R_0 = I + Ā_0 = [[2, .5], [.5, 1]].
    // Layer 1: ([[1,0],[0,2]] + [[0,0],[1,0]]) / 2 = Ā_1 = [[.5, 0], [.5, 1]].
    // Ā_1 R_0 = [[1, .25], [1 + .5, .25 + 1]] = [[1, .25], [1.5, 1.25]].
    // R = R_0 + Ā_1 R_0 = [[3, .75], [2, 2.25]].
    let (a, g) = case();
    check_self(&a, &g, p(Method::Chefer), array![[3.0, 0.75], [2.0, 2.25]]);
}

#[test]
fn chefer_start_layer_last_only() {
    // K = 1 or K = -1: R = I + Ā_1 = [[1.5, 0], [.5, 2]].
    let (a, g) = case();
    for k in [1, -1] {
        let params = Params {
            start_layer: k,
            ..p(Method::Chefer)
        };
        check_self(&a, &g, params, array![[1.5, 0.0], [0.5, 2.0]]);
    }
    // K = -2 is layer 0: the whole stack.
    let params = Params {
        start_layer: -2,
        ..p(Method::Chefer)
    };
    check_self(&a, &g, params, array![[3.0, 0.75], [2.0, 2.25]]);
}

#[test]
fn chefer_max_heads() {
    // Layer 0 only: elementwise max of [[2,0],[0,0]] and [[0,1],[1,0]] = [[2,1],[1,0]].
    // R = I + Ā = [[3, 1], [1, 1]].
    let (a, g) = layer0();
    let params = Params {
        heads: Heads::Max,
        ..p(Method::Chefer)
    };
    check_self(&a, &g, params, array![[3.0, 1.0], [1.0, 1.0]]);
}

#[test]
fn chefer_gradnorm_heads() {
    // Layer 0 only: ‖G_0‖_F = sqrt(4 + 1 + 4 + 0) = 3, ‖G_1‖_F = sqrt(0 + 4 + 16 + 16) = 6,
    // weights 1/3 and 2/3. Ā = 1/3 [[2,0],[0,0]] + 2/3 [[0,1],[1,0]] = [[2/3, 2/3], [2/3, 0]].
    // R = I + Ā = [[5/3, 2/3], [2/3, 1]].
    let (a, g) = layer0();
    let params = Params {
        heads: Heads::GradNorm,
        ..p(Method::Chefer)
    };
    check_self(
        &a,
        &g,
        params,
        array![[5.0 / 3.0, 2.0 / 3.0], [2.0 / 3.0, 1.0]],
    );
}

#[test]
fn chefer_gradnorm_zero_gradients_is_uniform() {
    // Every gradient of the layer zero: uniform weights, Ā = 0, R = I (and no 0/0).
    let (a, _) = layer0();
    let g = Array4::zeros(a.dim());
    let params = Params {
        heads: Heads::GradNorm,
        ..p(Method::Chefer)
    };
    check_self(&a, &g, params, Array2::<f64>::eye(2));
}

#[test]
fn chefer_all_negative_gradients_give_identity() {
    // A ≥ 0 and ∇A < 0: every G⊙A ≤ 0 is clamped to 0, Ā = 0, R = I for every weighting.
    let (a, g) = case();
    let g = g.mapv(|x| -x.abs() - 0.5);
    for heads in Heads::ALL {
        let params = Params {
            heads,
            ..p(Method::Chefer)
        };
        check_self(&a, &g, params, Array2::<f64>::eye(2));
    }
}

#[test]
fn raw_head_mean_of_a_layer() {
    // Last layer (default -1): ([[.5,.5],[0,1]] + [[1,0],[.5,.5]]) / 2 = [[.75,.25],[.25,.75]].
    // Layer 0: ([[1,0],[.5,.5]] + [[.5,.5],[.25,.75]]) / 2 = [[.75,.25],[.375,.625]].
    let (a, g) = case();
    check_self(&a, &g, p(Method::Raw), array![[0.75, 0.25], [0.25, 0.75]]);
    let params = Params {
        layer: 0,
        ..p(Method::Raw)
    };
    check_self(&a, &g, params, array![[0.75, 0.25], [0.375, 0.625]]);
}

#[test]
fn rollout_mean_fusion() {
    // Â_0 = ([[.75,.25],[.375,.625]] + I) / row sums (2, 2) = [[.875,.125],[.1875,.8125]].
    // Â_1 = ([[.75,.25],[.25,.75]] + I) / (2, 2) = [[.875,.125],[.125,.875]].
    // J = Â_1 Â_0:
    //   row 0: [.875·.875 + .125·.1875, .875·.125 + .125·.8125] = [.7890625, .2109375]
    //   row 1: [.125·.875 + .875·.1875, .125·.125 + .875·.8125] = [.2734375, .7265625]
    let (a, g) = case();
    check_self(
        &a,
        &g,
        p(Method::Rollout),
        array![[0.7890625, 0.2109375], [0.2734375, 0.7265625]],
    );
}

#[test]
fn rollout_max_and_min_fusion() {
    // Last layer only (K = -1). Max of the heads [[1,.5],[.5,1]]; + I = [[2,.5],[.5,2]];
    // / 2.5 = [[.8,.2],[.2,.8]]. Min: [[.5,0],[0,.5]] + I = 1.5 I, / 1.5 = I.
    let (a, g) = case();
    let max = Params {
        fusion: Fusion::Max,
        start_layer: -1,
        ..p(Method::Rollout)
    };
    check_self(&a, &g, max, array![[0.8, 0.2], [0.2, 0.8]]);
    let min = Params {
        fusion: Fusion::Min,
        ..max
    };
    check_self(&a, &g, min, Array2::<f64>::eye(2));
}

#[test]
fn grad_rollout_clamps_after_the_mean() {
    // Layer 0: mean_h(A⊙G) = ([[2,0],[-1,0]] + [[0,1],[1,-3]]) / 2 = [[1,.5],[0,-1.5]];
    // clamp: [[1,.5],[0,0]] (clamping per head first would give .5 at (1,0)).
    // + I = [[2,.5],[0,1]], / (2.5, 1): Â_0 = [[.8,.2],[0,1]].
    // Layer 1: ([[1,0],[0,2]] + [[0,0],[1,-1]]) / 2 = [[.5,0],[.5,.5]]; + I, / (1.5, 2):
    // Â_1 = [[1,0],[.25,.75]].
    // J = Â_1 Â_0 = [[.8,.2],[.25·.8, .25·.2 + .75]] = [[.8,.2],[.2,.8]].
    let (a, g) = case();
    check_self(
        &a,
        &g,
        p(Method::GradRollout),
        array![[0.8, 0.2], [0.2, 0.8]],
    );
}

#[test]
fn gradcam_weights_heads_by_mean_gradient() {
    // Last layer: w_0 = mean [[2,0],[2,2]] = 1.5, w_1 = mean [[0,0],[2,-2]] = 0.
    // map = max(0, (1.5·[[.5,.5],[0,1]] + 0) / 2) = [[.375,.375],[0,.75]].
    // Layer 0: w_0 = (2+1-2+0)/4 = .25, w_1 = (0+2+4-4)/4 = .5.
    // (.25·[[1,0],[.5,.5]] + .5·[[.5,.5],[.25,.75]]) / 2 = [[.25,.125],[.125,.25]].
    let (a, g) = case();
    check_self(
        &a,
        &g,
        p(Method::GradCam),
        array![[0.375, 0.375], [0.0, 0.75]],
    );
    let params = Params {
        layer: 0,
        ..p(Method::GradCam)
    };
    check_self(&a, &g, params, array![[0.25, 0.125], [0.125, 0.25]]);
    // All-negative gradients: negative weights, the map clamps to 0.
    let neg = g.mapv(|_| -1.0);
    check_self(&a, &neg, p(Method::GradCam), Array2::<f64>::zeros((2, 2)));
}

#[test]
fn gradsam_is_attention_times_positive_gradient_over_every_layer_and_head() {
    // A ⊙ max(0, G) per head:
    //   layer 0: [[2, 0], [0, 0]] and [[0, 1], [1, 0]];  layer 1: [[1, 0], [0, 2]] and [[0, 0], [1, 0]].
    // Sum [[3, 1], [2, 2]], over L·H = 4: [[.75, .25], [.5, .5]].
    let (a, g) = case();
    check_self(&a, &g, p(Method::GradSam), array![[0.75, 0.25], [0.5, 0.5]]);
    // The start layer and the layer do not apply: every layer is taken.
    let params = Params {
        start_layer: 1,
        layer: 0,
        ..p(Method::GradSam)
    };
    check_self(&a, &g, params, array![[0.75, 0.25], [0.5, 0.5]]);
    // The gradient is clamped, not the product: a negative attention (invalid, but finite)
    // times a positive gradient counts.
    let mut neg = a.clone();
    neg[[0, 0, 0, 0]] = -1.0;
    // layer 0 head 0 row 0: [-1·2, 0·1] = [-2, 0]: the sum's row 0 becomes [-1, 1] / 4.
    check_self(
        &neg,
        &g,
        p(Method::GradSam),
        array![[-0.25, 0.25], [0.5, 0.5]],
    );
    // All gradients ≤ 0: the map is 0.
    let negg = g.mapv(|_| -1.0);
    check_self(&a, &negg, p(Method::GradSam), Array2::<f64>::zeros((2, 2)));
}

#[test]
fn methods_without_gradient_ignore_it_and_gradient_methods_need_it() {
    let (a, _) = case();
    for m in Method::ALL {
        let r = relevancy::self_attn_full(a.view(), None, &p(m));
        if m.needs_grad() {
            assert_eq!(r.unwrap_err(), RelevancyError::NoGradient { method: m });
            let r = relevancy::self_attn_row(a.view(), None, &p(m), 0);
            assert_eq!(r.unwrap_err(), RelevancyError::NoGradient { method: m });
        } else {
            r.unwrap();
            // Even a gradient of the wrong shape, or full of NaN, is not looked at.
            let junk = Array4::from_elem((1, 1, 3, 3), f64::NAN);
            relevancy::self_attn_full(a.view(), Some(junk.view()), &p(m)).unwrap();
        }
    }
}

#[test]
fn non_finite_inputs_name_tensor_layer_and_head() {
    let (mut a, mut g) = case();
    g[[1, 0, 1, 1]] = f64::INFINITY;
    let err = relevancy::self_attn_full(a.view(), Some(g.view()), &p(Method::Chefer)).unwrap_err();
    assert_eq!(
        err,
        RelevancyError::NonFinite {
            tensor: "grad".into(),
            layer: 1,
            head: 0,
            value: f64::INFINITY
        }
    );
    // Attention is checked first, and a NaN in a layer the method does not use still counts.
    a[[0, 1, 0, 0]] = f64::NAN;
    for m in Method::ALL {
        let params = Params {
            start_layer: -1,
            ..p(m)
        };
        match relevancy::self_attn_row(a.view(), Some(g.view()), &params, 1).unwrap_err() {
            RelevancyError::NonFinite {
                tensor,
                layer,
                head,
                value,
            } => {
                assert_eq!((tensor.as_str(), layer, head), ("attn", 0, 1));
                assert!(value.is_nan());
            }
            e => panic!("{m:?}: {e:?}"),
        }
    }
}

#[test]
fn shape_and_layer_errors() {
    let (a, g) = case();
    fn shape<T>(r: Result<T, RelevancyError>) -> bool {
        matches!(r, Err(RelevancyError::Shape { .. }))
    }
    fn layer<T>(r: Result<T, RelevancyError>) -> bool {
        matches!(r, Err(RelevancyError::Layer { .. }))
    }
    // Not square.
    let rect = Array4::<f64>::zeros((2, 2, 2, 3));
    assert!(shape(relevancy::self_attn_full(
        rect.view(),
        Some(rect.view()),
        &p(Method::Chefer)
    )));
    // Gradient of another shape.
    let g3 = Array4::<f64>::zeros((2, 1, 2, 2));
    assert!(shape(relevancy::self_attn_full(
        a.view(),
        Some(g3.view()),
        &p(Method::Chefer)
    )));
    // No heads.
    let h0 = Array4::<f64>::zeros((2, 0, 2, 2));
    assert!(shape(relevancy::self_attn_full(
        h0.view(),
        Some(h0.view()),
        &p(Method::Raw)
    )));
    // Row out of range.
    assert!(shape(relevancy::self_attn_row(
        a.view(),
        Some(g.view()),
        &p(Method::Chefer),
        2
    )));
    // Layers: valid 0..=1 and -2..=-1.
    for k in [2, -3, 7] {
        let sl = Params {
            start_layer: k,
            ..p(Method::Chefer)
        };
        assert!(layer(relevancy::self_attn_full(
            a.view(),
            Some(g.view()),
            &sl
        )));
        let ro = Params {
            start_layer: k,
            ..p(Method::Rollout)
        };
        assert!(layer(relevancy::self_attn_row(a.view(), None, &ro, 0)));
        let l = Params {
            layer: k,
            ..p(Method::GradCam)
        };
        assert!(layer(relevancy::self_attn_full(
            a.view(),
            Some(g.view()),
            &l
        )));
    }
    let e = relevancy::self_attn_full(
        a.view(),
        None,
        &Params {
            layer: 2,
            ..p(Method::Raw)
        },
    )
    .unwrap_err();
    assert_eq!(
        e.to_string(),
        "layer 2 is out of range for 2 layers (valid: 0..=1, or -2..=-1)"
    );
}

#[test]
fn empty_inputs() {
    // L = 0: chefer and rollout give I; raw and gradcam have no layer to show; gradsam is 0.
    let a = Array4::<f64>::zeros((0, 2, 3, 3));
    for m in [Method::Chefer, Method::Rollout, Method::GradRollout] {
        let r = relevancy::self_attn_full(a.view(), Some(a.view()), &p(m)).unwrap();
        assert_eq!(r, Array2::<f64>::eye(3));
        let row = relevancy::self_attn_row(a.view(), Some(a.view()), &p(m), 2).unwrap();
        assert_eq!(row.to_vec(), vec![0.0, 0.0, 1.0]);
    }
    for m in [Method::Raw, Method::GradCam] {
        let r = relevancy::self_attn_full(a.view(), Some(a.view()), &p(m));
        assert!(matches!(r, Err(RelevancyError::Layer { .. })), "{m:?}");
    }
    // Grad-SAM's mean over no layer: 0.
    let r = relevancy::self_attn_full(a.view(), Some(a.view()), &p(Method::GradSam)).unwrap();
    assert_eq!(r, Array2::<f64>::zeros((3, 3)));
    // N = 0: an empty matrix, and no valid row.
    let a = Array4::<f64>::zeros((2, 2, 0, 0));
    for m in Method::ALL {
        let r = relevancy::self_attn_full(a.view(), Some(a.view()), &p(m)).unwrap();
        assert_eq!(r.dim(), (0, 0));
        let r = relevancy::self_attn_row(a.view(), Some(a.view()), &p(m), 0);
        assert!(matches!(r, Err(RelevancyError::Shape { .. })));
    }
}

#[test]
fn rollout_zero_sum_rows_become_identity_rows() {
    // Negative "attention" (finite, invalid): row 0 of the head mean is [-1, 0]; + I = [0, 0],
    // which sums to 0: an identity row, not NaN. Row 1 = [.5, .5] + [0, 1] -> [.25, .75].
    let a = Array4::from_shape_vec((1, 1, 2, 2), vec![-1.0, 0.0, 0.5, 0.5]).unwrap();
    let r = relevancy::self_attn_full(a.view(), None, &p(Method::Rollout)).unwrap();
    assert_close(r.view(), &array![[1.0, 0.0], [0.25, 0.75]]);
    let row = relevancy::self_attn_row(a.view(), None, &p(Method::Rollout), 0).unwrap();
    assert_eq!(row.to_vec(), vec![1.0, 0.0]);
}

#[test]
fn overflow_of_finite_inputs_is_an_error_not_a_nan() {
    let a = Array4::from_elem((2, 1, 3, 3), 1e200);
    let g = Array4::from_elem((2, 1, 3, 3), 1e200);
    let r = relevancy::self_attn_full(a.view(), Some(g.view()), &p(Method::Chefer));
    assert!(matches!(r, Err(RelevancyError::NonFinite { .. })), "{r:?}");
    for heads in Heads::ALL {
        let params = Params {
            heads,
            ..p(Method::Chefer)
        };
        let r = relevancy::self_attn_row(a.view(), Some(g.view()), &params, 0);
        assert!(matches!(r, Err(RelevancyError::NonFinite { .. })), "{r:?}");
    }
}

/// The encoder-decoder case: N = 2 encoder tokens, Q = 2 queries, Le = Ld = 1, H = 1.
///
/// Encoder:  A = [[.5,.5],[.5,.5]]  G = [[2,2],[0,0]]  Ā_e = [[1,1],[0,0]]
/// Decoder:  A = [[1,0],[.5,.5]]    G = [[1,0],[2,0]]  Ā_d = [[1,0],[1,0]]
/// Cross:    A = [[.25,.75],[1,0]]  G = [[4,0],[1,1]]  Ā_c = [[1,0],[1,0]]
struct Ed {
    enc: (Array4<f64>, Array4<f64>),
    dec: (Array4<f64>, Array4<f64>),
    cross: (Array4<f64>, Array4<f64>),
}

fn t(v: [f64; 4]) -> Array4<f64> {
    Array4::from_shape_vec((1, 1, 2, 2), v.to_vec()).unwrap()
}

fn ed() -> Ed {
    Ed {
        enc: (t([0.5, 0.5, 0.5, 0.5]), t([2.0, 2.0, 0.0, 0.0])),
        dec: (t([1.0, 0.0, 0.5, 0.5]), t([1.0, 0.0, 2.0, 0.0])),
        cross: (t([0.25, 0.75, 1.0, 0.0]), t([4.0, 0.0, 1.0, 1.0])),
    }
}

fn check_ed(e: &Ed, params: Params, want: Array2<f64>) {
    let attn = EncDec {
        encoder: e.enc.0.view(),
        decoder: e.dec.0.view(),
        cross: e.cross.0.view(),
    };
    let grad = EncDec {
        encoder: e.enc.1.view(),
        decoder: e.dec.1.view(),
        cross: e.cross.1.view(),
    };
    let full = relevancy::encdec_full(&attn, Some(&grad), &params).unwrap();
    assert_close(full.view(), &want);
    for q in 0..want.nrows() {
        let row = relevancy::encdec_row(&attn, Some(&grad), &params, q).unwrap();
        assert_close(
            row.view().insert_axis(ndarray::Axis(0)),
            &want.slice(s![q..q + 1, ..]).to_owned(),
        );
    }
}

#[test]
fn encdec_chefer() {
    // R_ee = I + Ā_e = [[2,1],[0,1]]; R_ee − I = [[1,1],[0,0]]: row 0 / 2 = [.5,.5]; row 1
    // sums to 0 and stays an identity row: n(R_ee) = [[1.5,.5],[0,1]].
    // Decoder self: R_dd = I + Ā_d = [[2,0],[1,1]]; R_de = 0 + Ā_d·0 = 0.
    // n(R_dd): R_dd − I = [[1,0],[1,0]], rows sum to 1, + I: [[2,0],[1,1]]; transposed
    // [[2,1],[0,1]].
    // Cross: Ā_c n(R_ee) = [[1.5,.5],[1.5,.5]]; n(R_dd)ᵀ · that = [[4.5,1.5],[1.5,.5]].
    // (Chefer's code would divide 0/0 in row 1 of n(R_ee) and zero the whole NaN product.)
    check_ed(&ed(), p(Method::Chefer), array![[4.5, 1.5], [1.5, 0.5]]);
}

#[test]
fn encdec_chefer_negative_gradients_give_zero() {
    let mut e = ed();
    for x in [&mut e.enc.1, &mut e.dec.1, &mut e.cross.1] {
        x.mapv_inplace(|v| -v.abs() - 1.0);
    }
    check_ed(&e, p(Method::Chefer), Array2::<f64>::zeros((2, 2)));
}

#[test]
fn encdec_baselines() {
    let e = ed();
    // raw: the head mean of the (last) cross layer.
    check_ed(&e, p(Method::Raw), array![[0.25, 0.75], [1.0, 0.0]]);
    // gradcam: w = mean G_cross = (4 + 0 + 1 + 1) / 4 = 1.5; map = 1.5 A.
    check_ed(&e, p(Method::GradCam), array![[0.375, 1.125], [1.5, 0.0]]);
    // gradsam: the cross-attention times its clamped gradient, one layer, one head:
    // [[.25·4, .75·0], [1·1, 0·1]].
    check_ed(&e, p(Method::GradSam), array![[1.0, 0.0], [1.0, 0.0]]);
    // rollout: R_ee = (A_e + I) / 2 = [[.75,.25],[.25,.75]];
    // R_dd = ([[1,0],[.5,.5]] + I) / (2, 2) = [[1,0],[.25,.75]]; C = A_cross.
    // C R_ee = [[.375,.625],[.75,.25]]; R_ddᵀ = [[1,.25],[0,.75]];
    // R_ddᵀ C R_ee = [[.375 + .1875, .625 + .0625], [.5625, .1875]].
    check_ed(
        &e,
        p(Method::Rollout),
        array![[0.5625, 0.6875], [0.5625, 0.1875]],
    );
    // grad-rollout: encoder max(0, A⊙G) = [[1,1],[0,0]], + I, / (3, 1) = [[2/3,1/3],[0,1]];
    // decoder [[1,0],[1,0]] + I, / (2, 2) = [[1,0],[.5,.5]]; C = [[1,0],[1,0]].
    // C R_ee = [[2/3,1/3],[2/3,1/3]]; R_ddᵀ = [[1,.5],[0,.5]] -> [[1, .5], [1/3, 1/6]].
    check_ed(
        &e,
        p(Method::GradRollout),
        array![[1.0, 0.5], [1.0 / 3.0, 1.0 / 6.0]],
    );
}

#[test]
fn encdec_errors_and_edges() {
    let e = ed();
    let enc = e.enc.0.view();
    // Cross of the wrong width.
    let bad = Array4::<f64>::zeros((1, 1, 2, 3));
    let attn = EncDec {
        encoder: enc,
        decoder: e.dec.0.view(),
        cross: bad.view(),
    };
    assert!(matches!(
        relevancy::encdec_full(&attn, Some(&attn), &p(Method::Chefer)),
        Err(RelevancyError::Shape { .. })
    ));
    // NaN in the cross gradient.
    let mut gc = e.cross.1.clone();
    gc[[0, 0, 1, 0]] = f64::NAN;
    let attn = EncDec {
        encoder: enc,
        decoder: e.dec.0.view(),
        cross: e.cross.0.view(),
    };
    let grad = EncDec {
        encoder: e.enc.1.view(),
        decoder: e.dec.1.view(),
        cross: gc.view(),
    };
    match relevancy::encdec_row(&attn, Some(&grad), &p(Method::Chefer), 0).unwrap_err() {
        RelevancyError::NonFinite {
            tensor,
            layer,
            head,
            ..
        } => {
            assert_eq!((tensor.as_str(), layer, head), ("grad/cross", 0, 0))
        }
        x => panic!("{x:?}"),
    }
    assert!(matches!(
        relevancy::encdec_full(&attn, None, &p(Method::GradCam)),
        Err(RelevancyError::NoGradient { .. })
    ));
    assert!(matches!(
        relevancy::encdec_row(&attn, None, &p(Method::Raw), 2),
        Err(RelevancyError::Shape { .. })
    ));
    // No decoder layers: chefer gives R_de = 0; the others have no cross layer.
    let d0 = Array4::<f64>::zeros((0, 1, 2, 2));
    let attn = EncDec {
        encoder: enc,
        decoder: d0.view(),
        cross: d0.view(),
    };
    let r = relevancy::encdec_full(&attn, Some(&attn), &p(Method::Chefer)).unwrap();
    assert_eq!(r, Array2::<f64>::zeros((2, 2)));
    let r = relevancy::encdec_row(&attn, Some(&attn), &p(Method::Chefer), 1).unwrap();
    assert_eq!(r.to_vec(), vec![0.0, 0.0]);
    for m in [
        Method::Raw,
        Method::Rollout,
        Method::GradRollout,
        Method::GradCam,
    ] {
        assert!(matches!(
            relevancy::encdec_full(&attn, Some(&attn), &p(m)),
            Err(RelevancyError::Layer { .. })
        ));
    }
}

fn m3(h: usize, q: usize, k: usize, v: &[f64]) -> Array3<f64> {
    Array3::from_shape_vec((h, q, k), v.to_vec()).unwrap()
}

#[test]
fn bimodal_rules_10_and_11() {
    // T = 1 text token, I = 2 image tokens, H = 1.
    // 1. SelfI: A = [[.5,.5],[0,1]], G = [[2,0],[0,1]] -> Ā = I; R_ii = I + Ā = 2I; R_it = 0.
    // 2. Co: ti A = [[.5,.5]], G = [[2,-2]] -> Ā_ti = [[1,0]];
    //        it A = [[1],[1]], G = [[1],[0]] -> Ā_it = [[1],[0]].
    //    Before: n(R_tt) = [1] (R_tt − I = 0: identity row); n(R_ii) = (I / 1) + I = 2I.
    //    R_ti += n(R_tt)ᵀ Ā_ti n(R_ii) = [[2,0]];  R_tt += Ā_ti R_it = 0;
    //    R_it += n(R_ii)ᵀ Ā_it n(R_tt) = [[2],[0]]; R_ii += Ā_it R_ti(before) = 0.
    // 3. SelfT: A = [[1]], G = [[.5]] -> Ā = .5: R_tt = 1.5, R_ti = [[2,0]] + .5 [[2,0]] = [[3,0]].
    // 4. Co, ti only (as Step 2): n(R_tt) = .5/.5 + 1 = 2, n(R_ii) = 2I:
    //    R_ti += 2 · [[1,0]] · 2I = [[4,0]] -> [[7,0]]; R_tt += Ā_ti R_it = [[1,0]]·[[2],[0]] = 2
    //    -> 3.5.
    let self_i = (
        m3(1, 2, 2, &[0.5, 0.5, 0.0, 1.0]),
        m3(1, 2, 2, &[2.0, 0.0, 0.0, 1.0]),
    );
    let ti = (m3(1, 1, 2, &[0.5, 0.5]), m3(1, 1, 2, &[2.0, -2.0]));
    let it = (m3(1, 2, 1, &[1.0, 1.0]), m3(1, 2, 1, &[1.0, 0.0]));
    let self_t = (m3(1, 1, 1, &[1.0]), m3(1, 1, 1, &[0.5]));
    fn at(x: &(Array3<f64>, Array3<f64>)) -> bimodal::Attention<'_> {
        bimodal::Attention {
            attn: x.0.view(),
            grad: x.1.view(),
        }
    }
    let blocks = [
        bimodal::Block::SelfI(at(&self_i)),
        bimodal::Block::Co {
            ti: Some(at(&ti)),
            it: Some(at(&it)),
        },
        bimodal::Block::SelfT(at(&self_t)),
        bimodal::Block::Co {
            ti: Some(at(&ti)),
            it: None,
        },
    ];
    for heads in Heads::ALL {
        // H = 1: every weighting is the same.
        let r = bimodal::relevancy(1, 2, &blocks, heads).unwrap();
        assert_close(r.tt.view(), &array![[3.5]]);
        assert_close(r.ti.view(), &array![[7.0, 0.0]]);
        assert_close(r.it.view(), &array![[2.0], [0.0]]);
        assert_close(r.ii.view(), &array![[2.0, 0.0], [0.0, 2.0]]);
    }
    // No blocks: identities and zeros.
    let r = bimodal::relevancy(2, 3, &[], Heads::Mean).unwrap();
    assert_eq!(r.tt, Array2::<f64>::eye(2));
    assert_eq!(r.ii, Array2::<f64>::eye(3));
    assert_eq!(r.ti, Array2::<f64>::zeros((2, 3)));
    // A module of the wrong shape, and a NaN, name the block.
    let bad = [bimodal::Block::SelfT(at(&self_i))];
    assert!(matches!(
        bimodal::relevancy(1, 2, &bad, Heads::Mean),
        Err(RelevancyError::Shape { .. })
    ));
    let nan = (m3(1, 1, 1, &[f64::NAN]), m3(1, 1, 1, &[0.5]));
    let blocks = [
        bimodal::Block::SelfI(at(&self_i)),
        bimodal::Block::SelfT(at(&nan)),
    ];
    match bimodal::relevancy(1, 2, &blocks, Heads::Mean).unwrap_err() {
        RelevancyError::NonFinite { tensor, layer, .. } => {
            assert_eq!((tensor.as_str(), layer), ("attn/self_t", 1))
        }
        e => panic!("{e:?}"),
    }
}
