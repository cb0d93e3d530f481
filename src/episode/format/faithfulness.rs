//! `/faithfulness` (FORMAT.md, versions 1 and 2): its metadata read with
//! the episode, and one selection's arrays (strategy, target, measure) read on demand, in one
//! in-memory form for both versions.
//!
//! Version 2 stores, per strategy and target, the curves of the absolute change of two
//! quantities (the target's value and the action vector) and, per measure, the means as
//! attributes. A measure is one quantity times a factor per step: `*_relative` divides by the
//! step's own |y_0| (or ||a_0||), `*_spread` by the episode's spread of it. Version 1 stored the
//! relative deviations only; its absolute changes are the relative ones times |y_0| (the
//! target's `y0`) or ||a_0|| (the recorded action, `steps/inputs/_action`, which the replay
//! reproduced to 1e-6), so its spread measures are derived here, and their means computed when
//! the file is opened.

use ndarray::{Array1, Array2, Array3, Array4, ArrayD, Axis};

use crate::episode::tree::{join, Node, Sel, Tree};
use crate::episode::{EpisodeError, FaithMeans, FaithSel, Faithfulness, LayerTokens};

/// The measures, in the order a file lists them where it has the action.
pub const MEASURES: [&str; 4] = [
    "action_spread",
    "target_spread",
    "target_relative",
    "action_relative",
];

/// What a measure is: (quantity, relative).
pub fn measure_parts(measure: &str) -> Option<(&'static str, bool)> {
    Some(match measure {
        "action_spread" => ("action", false),
        "target_spread" => ("target", false),
        "target_relative" => ("target", true),
        "action_relative" => ("action", true),
        _ => return None,
    })
}

/// A measure in words, for a report or a panel.
pub fn measure_words(measure: &str) -> &'static str {
    match measure {
        "action_spread" => "the action's change over the episode's action spread",
        "target_spread" => "the target's change over its spread over the episode",
        "target_relative" => {
            "the target's change relative to its value at the step (ill-conditioned)"
        }
        "action_relative" => "the action's change relative to its norm at the step",
        _ => "an unknown measure",
    }
}

/// The trapezoid area under a curve over `x` (FORMAT.md: x = k / M in [0, 1]).
pub fn trapezoid(x: &[f64], y: &[f64]) -> f64 {
    x.windows(2)
        .zip(y.windows(2))
        .map(|(x, y)| (x[1] - x[0]) * (y[0] + y[1]) / 2.0)
        .sum()
}

const SHAPLEY: &str = "shapley";

/// Reads a dataset whole as f64 (a closure over the tree at open, or the episode's source).
type Read<'a> = dyn Fn(&str) -> Result<ArrayD<f64>, EpisodeError> + 'a;

/// `a`, read from dataset `path` of `file`, in `D` if its shape is `dims` (0: any length), else
/// the error naming both shapes.
pub fn shaped<D: ndarray::Dimension>(
    file: &std::path::Path,
    path: &str,
    a: ArrayD<f64>,
    dims: &[usize],
) -> Result<ndarray::Array<f64, D>, EpisodeError> {
    let ok = a.ndim() == dims.len()
        && a.shape()
            .iter()
            .zip(dims)
            .all(|(&got, &want)| want == 0 || got == want);
    if !ok {
        let want: Vec<String> = dims
            .iter()
            .map(|&d| if d == 0 { "*".into() } else { d.to_string() })
            .collect();
        return Err(EpisodeError::invalid(
            file,
            format!("dataset '{path}'"),
            format!("shape [{}]", want.join(", ")),
            format!("shape {:?}", a.shape()),
        ));
    }
    Ok(a.into_dimensionality::<D>().expect("checked: the rank"))
}

/// One selection's arrays, the measure applied: what a view of the evaluation reads.
#[derive(Debug, Clone)]
pub struct FaithArrays {
    pub sel: FaithSel,
    pub version: i64,
    pub steps: usize,
    /// [T, K] the points' k (-1: none); [T] M; [T] kept queries' rows a knockout zeroed.
    pub k: Array2<f64>,
    pub n_removable: Array1<f64>,
    pub zero_rows: Array1<f64>,
    /// [T] the target's value with nothing removed.
    pub y0: Array1<f64>,
    /// The method keys (P), `shapley` among them.
    pub keys: Vec<String>,
    /// [T, P, 2, K] deletion and insertion curves in the measure (tie-averaged, version 2).
    pub curves: Array4<f64>,
    /// [T, P, 2, K] their standard errors where sampled (version 2).
    pub curves_se: Option<Array4<f64>>,
    /// [T, P, 2] the least and largest gap over the orders consistent with the row (version 2).
    pub gap_range: Option<Array3<f64>>,
    /// [T, P] each method's agreement with |Shapley|.
    pub spearman: Array2<f64>,
    pub top1: Array2<f64>,
    /// [T, P] tied removable tokens (version 2).
    pub ties: Option<Array2<f64>>,
    /// [T, P, N] the deletion order by the tie rule (-1 past M).
    pub order: Array3<f64>,
    /// [T, 2, K] the random orders' mean deletion curve and its spread; [T, 2] their areas'.
    pub random: Option<(Array3<f64>, Array2<f64>)>,
    /// [T, N] values, [T, N] standard errors, [T] exact.
    pub shapley: Option<(Array2<f64>, Array2<f64>, Array1<f64>)>,
    /// [T, N] the Shapley values of the measure's deviation, which order the `shapley` row's
    /// curves (`deviation_shapley_<q>`: files with the attr `shapley_curves`; else `None` and the
    /// row follows |`shapley_values`|).
    pub shapley_deviation: Option<Array2<f64>>,
    /// The measure's scale (NaN: relative) and its definition.
    pub scale: f64,
    pub description: String,
}

impl FaithArrays {
    /// The x of step `t`'s points (k / M) and how many there are.
    pub fn xs(&self, t: usize) -> Vec<f64> {
        let m = self.n_removable.get(t).copied().unwrap_or(0.0).max(0.0);
        (0..self.k.ncols())
            .filter(|&j| self.k[[t, j]] >= 0.0)
            .map(|j| if m == 0.0 { 0.0 } else { self.k[[t, j]] / m })
            .collect()
    }
    /// Whether step `t` was evaluated.
    pub fn evaluated(&self, t: usize) -> bool {
        self.k.ncols() > 0 && self.k[[t, 0]] >= 0.0
    }
    /// Step `t`'s deletion and insertion areas of method `p`.
    pub fn areas(&self, t: usize, p: usize) -> (f64, f64) {
        let x = self.xs(t);
        let n = x.len();
        let c = |j: usize| -> Vec<f64> { (0..n).map(|i| self.curves[[t, p, j, i]]).collect() };
        (trapezoid(&x, &c(0)), trapezoid(&x, &c(1)))
    }
    /// The means over the evaluated steps, one per key (ranked by mean gap).
    pub fn means(&self) -> Vec<FaithMeans> {
        let steps: Vec<usize> = (0..self.steps).filter(|&t| self.evaluated(t)).collect();
        let n = steps.len().max(1) as f64;
        let mut out: Vec<FaithMeans> = self
            .keys
            .iter()
            .enumerate()
            .map(|(p, key)| {
                let (mut d, mut i, mut vr, mut lo, mut hi) = (0.0, 0.0, 0.0, 0.0, 0.0);
                let (mut sp, mut t1, mut tied) = (0.0, 0.0, 0i64);
                for &t in &steps {
                    let (a, b) = self.areas(t, p);
                    d += a;
                    i += b;
                    let r = self.random.as_ref().map_or(f64::NAN, |(_, ar)| ar[[t, 0]]);
                    vr += a - r;
                    match &self.gap_range {
                        Some(g) => {
                            lo += g[[t, p, 0]];
                            hi += g[[t, p, 1]];
                        }
                        None => {
                            lo = f64::NAN;
                            hi = f64::NAN;
                        }
                    }
                    sp += self.spearman[[t, p]];
                    t1 += self.top1[[t, p]];
                    if let Some(ties) = &self.ties {
                        tied += (ties[[t, p]] > 0.0) as i64;
                    }
                }
                FaithMeans {
                    strategy: self.sel.strategy.clone(),
                    target: self.sel.target.clone(),
                    measure: self.sel.measure.clone(),
                    key: key.clone(),
                    deletion_area: d / n,
                    insertion_area: i / n,
                    gap: (d - i) / n,
                    vs_random: vr / n,
                    gap_min: lo / n,
                    gap_max: hi / n,
                    spearman: sp / n,
                    top1: t1 / n,
                    tie_steps: self.ties.as_ref().map(|_| tied),
                    rank: None,
                }
            })
            .collect();
        let mut order: Vec<usize> = (0..out.len()).filter(|&p| out[p].key != SHAPLEY).collect();
        order.sort_by(|&a, &b| {
            let g = |x: f64| if x.is_finite() { x } else { f64::NEG_INFINITY };
            g(out[b].gap).total_cmp(&g(out[a].gap)).then(a.cmp(&b))
        });
        for (r, &p) in order.iter().enumerate() {
            out[p].rank = Some(r as i64 + 1);
        }
        out
    }
}

fn strs(tr: &dyn Tree, path: &str, name: &str) -> Result<Vec<String>, EpisodeError> {
    Ok(tr
        .attr(path, name)?
        .and_then(|a| a.as_strs())
        .unwrap_or_default())
}

fn num(tr: &dyn Tree, path: &str, name: &str) -> Result<f64, EpisodeError> {
    Ok(tr
        .attr(path, name)?
        .and_then(|a| a.as_f64())
        .unwrap_or(f64::NAN))
}

/// The group's metadata, `None` where the file has none.
pub fn read_faithfulness(tr: &dyn Tree) -> Result<Option<Faithfulness>, EpisodeError> {
    if tr.node("faithfulness")? != Node::Group {
        return Ok(None);
    }
    let g = "faithfulness";
    let version = tr
        .attr(g, "format_version")?
        .and_then(|a| a.as_int())
        .unwrap_or(1);
    if version > 2 {
        return Err(EpisodeError::invalid(
            tr.file(),
            "group '/faithfulness' attr 'format_version'".to_string(),
            "1 or 2 (this attnscope reads those)",
            format!("{version}"),
        ));
    }
    let mut f = Faithfulness {
        version,
        targets: strs(tr, g, "targets")?,
        methods: strs(tr, g, "methods")?,
        points: num(tr, g, "points")?.max(0.0) as usize,
        random_orders: num(tr, g, "random_orders")?.max(0.0) as usize,
        policy: tr
            .attr(g, "policy")?
            .and_then(|a| a.as_str().map(str::to_string))
            .unwrap_or_default(),
        steps_evaluated: num(tr, g, "steps_evaluated")?.max(0.0) as usize,
        action: tr
            .attr(g, "action")?
            .and_then(|a| a.as_str().map(|s| s == "yes"))
            .unwrap_or(false),
        ..Default::default()
    };
    for target in &f.targets {
        let tg = if version == 1 {
            join(g, target)
        } else {
            join(
                g,
                &join(
                    &strs(tr, g, "strategies")?
                        .first()
                        .cloned()
                        .unwrap_or_default(),
                    target,
                ),
            )
        };
        if tr.node(&tg)? != Node::Group {
            return Err(EpisodeError::missing(
                tr.file(),
                format!("group '{tg}' (listed in attr 'targets' of '/faithfulness')"),
            ));
        }
    }
    if version == 1 {
        read_v1(tr, &mut f)?;
    } else {
        read_v2(tr, &mut f)?;
    }
    Ok(Some(f))
}

fn read_v2(tr: &dyn Tree, f: &mut Faithfulness) -> Result<(), EpisodeError> {
    let g = "faithfulness";
    f.strategies = strs(tr, g, "strategies")?;
    f.measures = strs(tr, g, "measures")?;
    for strategy in f.strategies.clone() {
        for target in f.targets.clone() {
            for measure in f.measures.clone() {
                let mg = join(
                    g,
                    &join(&strategy, &join(&target, &join("measures", &measure))),
                );
                if tr.node(&mg)? != Node::Group {
                    return Err(EpisodeError::missing(
                        tr.file(),
                        format!("group '{mg}' (a strategy, target and measure the group lists)"),
                    ));
                }
                let sel = FaithSel::new(&strategy, &target, &measure);
                let floats = |name: &str| -> Result<Vec<f64>, EpisodeError> {
                    let v = tr
                        .attr(&mg, name)?
                        .and_then(|a| a.as_floats())
                        .unwrap_or_default();
                    if v.len() != f.methods.len() {
                        return Err(EpisodeError::invalid(
                            tr.file(),
                            format!("attr '{name}' of '{mg}'"),
                            format!("{} numbers (one per method)", f.methods.len()),
                            format!("{}", v.len()),
                        ));
                    }
                    Ok(v)
                };
                let (d, i, gap, vr) = (
                    floats("deletion_area")?,
                    floats("insertion_area")?,
                    floats("gap")?,
                    floats("vs_random")?,
                );
                let (lo, hi, sp, t1) = (
                    floats("gap_min")?,
                    floats("gap_max")?,
                    floats("spearman")?,
                    floats("top1")?,
                );
                let (ties, rank) = (floats("tie_steps")?, floats("rank")?);
                for (p, key) in f.methods.iter().enumerate() {
                    f.means.push(FaithMeans {
                        strategy: strategy.clone(),
                        target: target.clone(),
                        measure: measure.clone(),
                        key: key.clone(),
                        deletion_area: d[p],
                        insertion_area: i[p],
                        gap: gap[p],
                        vs_random: vr[p],
                        gap_min: lo[p],
                        gap_max: hi[p],
                        spearman: sp[p],
                        top1: t1[p],
                        tie_steps: Some(ties[p] as i64),
                        rank: (rank[p] > 0.0).then_some(rank[p] as i64),
                    });
                }
                f.ranking.push((sel.clone(), strs(tr, &mg, "ranking")?));
                f.random.push((
                    sel.clone(),
                    num(tr, &mg, "random_area_mean")?,
                    num(tr, &mg, "random_area_std")?,
                ));
                let desc = tr
                    .attr(&mg, "description")?
                    .and_then(|a| a.as_str().map(str::to_string))
                    .unwrap_or_default();
                f.scales.push((sel, num(tr, &mg, "scale")?, desc));
            }
        }
    }
    // The sanity check's last level (every layer random), per target.
    let sg = join(g, "sanity");
    if tr.node(&sg)? == Node::Group {
        let methods = strs(tr, &sg, "methods")?;
        for target in f.targets.clone() {
            let p = join(&sg, &join(&target, "spearman"));
            if tr.node(&p)? == Node::Absent {
                continue;
            }
            let rho = tr.read_f64(&p, Sel::All)?;
            let shape = rho.shape().to_vec();
            if shape.len() != 2 || shape[1] != methods.len() || shape[0] == 0 {
                return Err(EpisodeError::invalid(
                    tr.file(),
                    format!("dataset '{p}'"),
                    format!("shape [levels, {}] (one column per method)", methods.len()),
                    format!("shape {shape:?}"),
                ));
            }
            let last = shape[0] - 1;
            f.sanity.push((
                target.clone(),
                methods
                    .iter()
                    .enumerate()
                    .map(|(i, k)| (k.clone(), rho[[last, i]]))
                    .collect(),
            ));
            f.sanity_flagged
                .push((target.clone(), strs(tr, &join(&sg, &target), "flagged")?));
        }
    }
    Ok(())
}

fn read_v1(tr: &dyn Tree, f: &mut Faithfulness) -> Result<(), EpisodeError> {
    f.strategies = vec!["knockout".into()];
    let has_inputs_action = tr.node("steps/inputs/_action")? != Node::Absent;
    f.measures = if f.action && has_inputs_action {
        MEASURES.iter().map(|s| s.to_string()).collect()
    } else if f.action {
        vec![
            "target_spread".into(),
            "target_relative".into(),
            "action_relative".into(),
        ]
    } else {
        vec!["target_spread".into(), "target_relative".into()]
    };
    let read = |p: &str| tr.read_f64(p, Sel::All);
    for target in f.targets.clone() {
        for measure in f.measures.clone() {
            let sel = FaithSel::new("knockout", &target, &measure);
            let a = load_v1(tr.file(), &read, f, &sel)?;
            f.means.extend(a.means());
            let mut ranked: Vec<&FaithMeans> = f
                .means
                .iter()
                .filter(|m| m.target == target && m.measure == measure && m.rank.is_some())
                .collect();
            ranked.sort_by_key(|m| m.rank);
            f.ranking
                .push((sel.clone(), ranked.iter().map(|m| m.key.clone()).collect()));
            let steps: Vec<usize> = (0..a.steps).filter(|&t| a.evaluated(t)).collect();
            let n = steps.len().max(1) as f64;
            let (rm, rs) = match &a.random {
                Some((_, ar)) => (
                    steps.iter().map(|&t| ar[[t, 0]]).sum::<f64>() / n,
                    steps.iter().map(|&t| ar[[t, 1]]).sum::<f64>() / n,
                ),
                None => (f64::NAN, f64::NAN),
            };
            f.random.push((sel.clone(), rm, rs));
            f.scales.push((sel, a.scale, a.description.clone()));
        }
    }
    Ok(())
}

/// The per-step factor from a version 1 relative curve to `measure`, the scale and its words.
fn v1_factor(
    file: &std::path::Path,
    read: &Read,
    f: &Faithfulness,
    sel: &FaithSel,
    steps: usize,
    evaluated: &[usize],
) -> Result<(Array1<f64>, f64, String), EpisodeError> {
    let Some((quantity, relative)) = measure_parts(&sel.measure) else {
        return Err(unknown_measure(file, f, &sel.measure));
    };
    if relative {
        return Ok((
            Array1::ones(steps),
            f64::NAN,
            "the relative deviation the file stores (FORMAT.md version 1)".into(),
        ));
    }
    // |y_0| per step (the target) or ||a_0|| (the recorded action), and its spread.
    let (norm, spread): (Array1<f64>, f64) = if quantity == "target" {
        let p = format!("faithfulness/{}/y0", sel.target);
        let y0: Array1<f64> = shaped(file, &p, read(&p)?, &[steps])?;
        let v: Vec<f64> = evaluated.iter().map(|&t| y0[t]).collect();
        let m = v.iter().sum::<f64>() / v.len().max(1) as f64;
        let sd = (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / v.len().max(1) as f64).sqrt();
        (y0.mapv(f64::abs), sd)
    } else {
        let p = "steps/inputs/_action";
        let a: Array2<f64> = shaped(file, p, read(p)?, &[steps, 0])?;
        let n = evaluated.len().max(1) as f64;
        let mean = evaluated
            .iter()
            .fold(Array1::<f64>::zeros(a.ncols()), |acc, &t| acc + a.row(t))
            / n;
        let sd = (evaluated
            .iter()
            .map(|&t| (&a.row(t) - &mean).mapv(|x| x * x).sum())
            .sum::<f64>()
            / n)
            .sqrt();
        (a.map_axis(Axis(1), |r| r.mapv(|x| x * x).sum().sqrt()), sd)
    };
    let s = if spread > 0.0 { spread } else { 1.0 };
    let fac = norm.mapv(|x| if x > 0.0 { x / s } else { 1.0 / s });
    let words = format!(
        "{} (derived from FORMAT.md version 1's relative deviation times {}){}",
        measure_words(&sel.measure),
        if quantity == "target" {
            "|y0|"
        } else {
            "the recorded action's norm"
        },
        if spread > 0.0 {
            String::new()
        } else {
            "; the spread is 0, so the change is not scaled".into()
        }
    );
    Ok((fac, spread, words))
}

fn unknown_measure(file: &std::path::Path, f: &Faithfulness, m: &str) -> EpisodeError {
    EpisodeError::not_found(
        file.display().to_string(),
        "faithfulness measure",
        m,
        f.measures.clone(),
    )
}

/// A version 1 group's arrays of one selection.
fn load_v1(
    file: &std::path::Path,
    read: &Read,
    f: &Faithfulness,
    sel: &FaithSel,
) -> Result<FaithArrays, EpisodeError> {
    let kk = read("faithfulness/k")?;
    let steps = kk.shape().first().copied().unwrap_or(0);
    let k: Array2<f64> = shaped(file, "faithfulness/k", kk, &[0, 0])?;
    let kpts = k.ncols();
    let evaluated: Vec<usize> = (0..steps)
        .filter(|&t| kpts > 0 && k[[t, 0]] >= 0.0)
        .collect();
    let (fac, scale, description) = v1_factor(file, read, f, sel, steps, &evaluated)?;
    let action = matches!(measure_parts(&sel.measure), Some(("action", _)));
    let sfx = if action { "_action" } else { "" };
    let g = format!("faithfulness/{}", sel.target);
    let p = f.methods.len();
    let mut curves = Array4::<f64>::zeros((steps, p, 2, kpts));
    let mut spearman = Array2::<f64>::zeros((steps, p));
    let mut top1 = Array2::<f64>::zeros((steps, p));
    let mut order_all: Option<Array3<f64>> = None;
    for (pi, key) in f.methods.iter().enumerate() {
        let m = format!("{g}/{key}");
        for (j, c) in ["deletion", "insertion"].iter().enumerate() {
            let path = format!("{m}/{c}{sfx}");
            let a: Array2<f64> = shaped(file, &path, read(&path)?, &[steps, kpts])?;
            for t in 0..steps {
                for i in 0..kpts {
                    curves[[t, pi, j, i]] = a[[t, i]] * fac[t];
                }
            }
        }
        let sp: Array1<f64> = shaped(
            file,
            &format!("{m}/spearman"),
            read(&format!("{m}/spearman"))?,
            &[steps],
        )?;
        let tp: Array1<f64> = shaped(
            file,
            &format!("{m}/top1"),
            read(&format!("{m}/top1"))?,
            &[steps],
        )?;
        spearman.column_mut(pi).assign(&sp);
        top1.column_mut(pi).assign(&tp);
        let op = format!("{m}/order");
        let o: Array2<f64> = shaped(file, &op, read(&op)?, &[steps, 0])?;
        let all = order_all.get_or_insert_with(|| Array3::from_elem((steps, p, o.ncols()), -1.0));
        if all.shape()[2] == o.ncols() {
            all.index_axis_mut(Axis(1), pi).assign(&o);
        }
    }
    let rg = format!("{g}/random");
    let random = match read(&format!("{rg}/deletion_mean{sfx}")) {
        Ok(dm) => {
            let dm: Array2<f64> = shaped(file, "random/deletion_mean", dm, &[steps, kpts])?;
            let ds: Array2<f64> = shaped(
                file,
                "random/deletion_std",
                read(&format!("{rg}/deletion_std{sfx}"))?,
                &[steps, kpts],
            )?;
            let am: Array1<f64> = shaped(
                file,
                "random/area_mean",
                read(&format!("{rg}/area_mean{sfx}"))?,
                &[steps],
            )?;
            let asd: Array1<f64> = shaped(
                file,
                "random/area_std",
                read(&format!("{rg}/area_std{sfx}"))?,
                &[steps],
            )?;
            let mut c = Array3::<f64>::zeros((steps, 2, kpts));
            let mut a = Array2::<f64>::zeros((steps, 2));
            for t in 0..steps {
                for i in 0..kpts {
                    c[[t, 0, i]] = dm[[t, i]] * fac[t];
                    c[[t, 1, i]] = ds[[t, i]] * fac[t];
                }
                a[[t, 0]] = am[t] * fac[t];
                a[[t, 1]] = asd[t] * fac[t];
            }
            Some((c, a))
        }
        Err(_) => None,
    };
    let shapley = if f.methods.iter().any(|m| m == SHAPLEY) {
        let sg = format!("{g}/{SHAPLEY}");
        Some((
            shaped(
                file,
                &format!("{sg}/values"),
                read(&format!("{sg}/values"))?,
                &[steps, 0],
            )?,
            shaped(
                file,
                &format!("{sg}/stderr"),
                read(&format!("{sg}/stderr"))?,
                &[steps, 0],
            )?,
            shaped(
                file,
                &format!("{sg}/exact"),
                read(&format!("{sg}/exact"))?,
                &[steps],
            )?,
        ))
    } else {
        None
    };
    Ok(FaithArrays {
        sel: sel.clone(),
        version: 1,
        steps,
        n_removable: shaped(
            file,
            "faithfulness/n_removable",
            read("faithfulness/n_removable")?,
            &[steps],
        )?,
        zero_rows: shaped(
            file,
            "faithfulness/zero_rows",
            read("faithfulness/zero_rows")?,
            &[steps],
        )?,
        y0: shaped(
            file,
            &format!("{g}/y0"),
            read(&format!("{g}/y0"))?,
            &[steps],
        )?,
        k,
        keys: f.methods.clone(),
        curves,
        curves_se: None,
        gap_range: None,
        spearman,
        top1,
        ties: None,
        order: order_all.unwrap_or_else(|| Array3::zeros((steps, p, 0))),
        random,
        shapley,
        shapley_deviation: None,
        scale,
        description,
    })
}

/// A version 2 group's arrays of one selection.
fn load_v2(
    file: &std::path::Path,
    read: &Read,
    f: &Faithfulness,
    sel: &FaithSel,
) -> Result<FaithArrays, EpisodeError> {
    let Some((quantity, relative)) = measure_parts(&sel.measure) else {
        return Err(unknown_measure(file, f, &sel.measure));
    };
    if !f.measures.contains(&sel.measure) {
        return Err(unknown_measure(file, f, &sel.measure));
    }
    let kk = read("faithfulness/k")?;
    let steps = kk.shape().first().copied().unwrap_or(0);
    let k: Array2<f64> = shaped(file, "faithfulness/k", kk, &[0, 0])?;
    let kpts = k.ncols();
    let p = f.methods.len();
    let tg = format!("faithfulness/{}/{}", sel.strategy, sel.target);
    let y0p = format!("faithfulness/y0/{}", sel.target);
    let y0: Array1<f64> = shaped(file, &y0p, read(&y0p)?, &[steps])?;
    let mg = format!("{tg}/measures/{}", sel.measure);
    let (scale, description) = f
        .scale_in(sel)
        .map(|(s, d)| (s, d.to_string()))
        .unwrap_or((f64::NAN, String::new()));
    let _ = mg;
    let fac: Array1<f64> = if relative {
        let base: Array1<f64> = if quantity == "target" {
            y0.mapv(f64::abs)
        } else {
            let a: Array2<f64> = shaped(
                file,
                "faithfulness/a0",
                read("faithfulness/a0")?,
                &[steps, 0],
            )?;
            a.map_axis(Axis(1), |r| r.mapv(|x| x * x).sum().sqrt())
        };
        base.mapv(|x| if x > 0.0 { 1.0 / x } else { 1.0 })
    } else {
        let s = if scale.is_finite() && scale > 0.0 {
            scale
        } else {
            1.0
        };
        Array1::from_elem(steps, 1.0 / s)
    };
    let r = |name: &str| read(&format!("{tg}/{name}"));
    let cp = format!("curves_{quantity}");
    let mut curves: Array4<f64> =
        shaped(file, &format!("{tg}/{cp}"), r(&cp)?, &[steps, p, 2, kpts])?;
    let scale4 = |a: &mut Array4<f64>| {
        for (t, mut s) in a.outer_iter_mut().enumerate() {
            s.mapv_inplace(|x| x * fac[t]);
        }
    };
    scale4(&mut curves);
    let sp = format!("curves_se_{quantity}");
    let mut se: Array4<f64> = shaped(file, &format!("{tg}/{sp}"), r(&sp)?, &[steps, p, 2, kpts])?;
    scale4(&mut se);
    let gp = format!("gap_range_{quantity}");
    let mut gr: Array3<f64> = shaped(file, &format!("{tg}/{gp}"), r(&gp)?, &[steps, p, 2])?;
    for (t, mut s) in gr.outer_iter_mut().enumerate() {
        s.mapv_inplace(|x| x * fac[t]);
    }
    let rp = format!("random_{quantity}");
    let mut rc: Array3<f64> = shaped(file, &format!("{tg}/{rp}"), r(&rp)?, &[steps, 2, kpts])?;
    let ap = format!("random_area_{quantity}");
    let mut ra: Array2<f64> = shaped(file, &format!("{tg}/{ap}"), r(&ap)?, &[steps, 2])?;
    for t in 0..steps {
        rc.index_axis_mut(Axis(0), t).mapv_inplace(|x| x * fac[t]);
        ra.row_mut(t).mapv_inplace(|x| x * fac[t]);
    }
    let zp = format!("faithfulness/{}/zero_rows", sel.strategy);
    let mut order: Array3<f64> = shaped(file, &format!("{tg}/order"), r("order")?, &[steps, p, 0])?;
    // Files with the deviations' Shapley values: the `shapley` row's curves follow them, and so
    // does its order here (the file's `order` keeps |phi| of the target, Spearman's reference).
    let dp = format!("deviation_shapley_{quantity}");
    let shapley_deviation: Option<Array2<f64>> = match r(&dp) {
        Ok(a) => Some(shaped(
            file,
            &format!("{tg}/{dp}"),
            a,
            &[steps, order.shape()[2]],
        )?),
        Err(_) => None,
    };
    let op = format!("deviation_order_{quantity}");
    if let (Ok(o), Some(si)) = (r(&op), f.methods.iter().position(|m| m == SHAPLEY)) {
        let o: Array2<f64> = shaped(file, &format!("{tg}/{op}"), o, &[steps, order.shape()[2]])?;
        order.index_axis_mut(Axis(1), si).assign(&o);
    }
    Ok(FaithArrays {
        sel: sel.clone(),
        version: 2,
        steps,
        n_removable: shaped(
            file,
            "faithfulness/n_removable",
            read("faithfulness/n_removable")?,
            &[steps],
        )?,
        zero_rows: shaped(file, &zp, read(&zp)?, &[steps])?,
        y0,
        k,
        keys: f.methods.clone(),
        curves,
        curves_se: Some(se),
        gap_range: Some(gr),
        spearman: shaped(file, &format!("{tg}/spearman"), r("spearman")?, &[steps, p])?,
        top1: shaped(file, &format!("{tg}/top1"), r("top1")?, &[steps, p])?,
        ties: Some(shaped(
            file,
            &format!("{tg}/ties"),
            r("ties")?,
            &[steps, p],
        )?),
        order,
        random: Some((rc, ra)),
        shapley: Some((
            shaped(
                file,
                &format!("{tg}/shapley_values"),
                r("shapley_values")?,
                &[steps, 0],
            )?,
            shaped(
                file,
                &format!("{tg}/shapley_stderr"),
                r("shapley_stderr")?,
                &[steps, 0],
            )?,
            shaped(
                file,
                &format!("{tg}/shapley_exact"),
                r("shapley_exact")?,
                &[steps],
            )?,
        )),
        shapley_deviation,
        scale,
        description,
    })
}

/// One selection's arrays, from `read` (the episode's source: `Episode::read_array`).
pub fn load(
    file: &std::path::Path,
    read: &Read,
    f: &Faithfulness,
    sel: &FaithSel,
) -> Result<FaithArrays, EpisodeError> {
    let known = |v: &[String], x: &str| v.iter().any(|s| s == x);
    if !known(&f.strategies, &sel.strategy) {
        return Err(EpisodeError::not_found(
            file.display().to_string(),
            "faithfulness strategy",
            &sel.strategy,
            f.strategies.clone(),
        ));
    }
    if !known(&f.targets, &sel.target) {
        return Err(EpisodeError::not_found(
            file.display().to_string(),
            "faithfulness target",
            &sel.target,
            f.targets.clone(),
        ));
    }
    if !known(&f.measures, &sel.measure) {
        return Err(unknown_measure(file, f, &sel.measure));
    }
    if f.version == 1 {
        load_v1(file, read, f, sel)
    } else {
        load_v2(file, read, f, sel)
    }
}

/// A dataset's shape, checked against what FORMAT.md says (`want`: 0 = any).
fn check_shape(tr: &dyn Tree, path: &str, want: &[usize]) -> Result<(), EpisodeError> {
    let Node::Dataset { shape, .. } = tr.node(path)? else {
        return Err(EpisodeError::missing(
            tr.file(),
            format!("dataset '{path}'"),
        ));
    };
    let ok = shape.len() == want.len() && shape.iter().zip(want).all(|(&g, &w)| w == 0 || g == w);
    if !ok {
        let w: Vec<String> = want
            .iter()
            .map(|&d| if d == 0 { "*".into() } else { d.to_string() })
            .collect();
        return Err(EpisodeError::invalid(
            tr.file(),
            format!("dataset '{path}'"),
            format!("shape [{}]", w.join(", ")),
            format!("shape {shape:?}"),
        ));
    }
    Ok(())
}

/// `/steps/layer_tokens` (FORMAT.md), shapes checked against T steps and N tokens.
pub(super) fn read_layer_tokens(
    tr: &dyn Tree,
    t: usize,
    n: usize,
) -> Result<Option<LayerTokens>, EpisodeError> {
    let g = "steps/layer_tokens";
    if tr.node(g)? != Node::Group {
        return Ok(None);
    }
    let mut out = LayerTokens::default();
    let gx = join(g, "gxi");
    if tr.node(&gx)? == Node::Group {
        for target in tr.members(&gx)? {
            check_shape(tr, &join(&gx, &target), &[t, 0, n])?;
            out.gxi.push(target);
        }
    }
    let vn = join(g, "value_norm");
    if tr.node(&vn)? != Node::Absent {
        check_shape(tr, &vn, &[t, 0, n, n])?;
        out.value_norm = true;
    }
    Ok(Some(out))
}

/// `/attribution/<method>/<target>` (FORMAT.md): per method, its targets.
pub(super) fn read_attributions(
    tr: &dyn Tree,
    t: usize,
    n: usize,
) -> Result<Vec<(String, Vec<String>)>, EpisodeError> {
    let g = "attribution";
    if tr.node(g)? != Node::Group {
        return Ok(Vec::new());
    }
    let mut out = Vec::new();
    for m in tr.members(g)? {
        let mg = join(g, &m);
        if tr.node(&mg)? != Node::Group {
            continue;
        }
        let mut targets = Vec::new();
        for target in tr.members(&mg)? {
            check_shape(tr, &join(&mg, &target), &[t, n])?;
            targets.push(target);
        }
        out.push((m, targets));
    }
    Ok(out)
}
