//! Finite-difference checks of every op's adjoint: for random parameters and
//! random inputs, the gradient of `L = sum(W * op(x, p))` (random weights `W`)
//! from the adjoint must match central differences, for every differentiable
//! parameter component, for a random direction in every input, and for every
//! choice of every enum parameter.

use super::{G, Image, InKind, Kind, OpSpec, P, ParamKind, ParamValue, find};
use crate::util::Rng;

/// Image side for the checks: small enough to be fast, even so blurs take
/// their downsampled path for wide sigmas.
const N: usize = 32;

/// Pass bound on `|adjoint - fd| / max(|adjoint|, |fd|, FLOOR)`.
pub const TOLERANCE: f64 = 1e-2;

/// Central-difference step, relative to a param's range: small, so that few
/// pixels straddle a kink (a clamp, a ramp key, a bilinear tap), yet large
/// enough for f32 rounding of the forward to stay below the tolerance.
const STEP: f64 = 1e-4;

/// Gradients smaller than this (the loss sums ~3000 unit-weighted pixels) are
/// compared in absolute terms, where f32 rounding of the forward dominates.
const FLOOR: f64 = 0.1;

/// A smooth random periodic image in about `[0.1, 0.9]` (a few random waves),
/// like the noises ops usually get; per-pixel noise would put a kink of the
/// bilinear lookups under almost every difference.
fn random_image(rng: &mut Rng, c: usize) -> Image {
    let waves: Vec<[f32; 4]> = (0..4 * c)
        .map(|_| {
            [
                rng.below(4) as f32 + 1.0,
                rng.below(7) as f32 - 3.0,
                rng.range_f32(0.0, std::f32::consts::TAU),
                rng.range_f32(0.5, 1.0),
            ]
        })
        .collect();
    Image::from_rows(N, c, |j, row| {
        let v = (j as f32 + 0.5) / N as f32;
        for i in 0..N {
            let u = (i as f32 + 0.5) / N as f32;
            for k in 0..c {
                let s: f32 = waves[4 * k..4 * k + 4]
                    .iter()
                    .map(|w| w[3] * (std::f32::consts::TAU * (w[0] * u + w[1] * v) + w[2]).sin())
                    .sum();
                row[i * c + k] = 0.5 + 0.12 * s;
            }
        }
    })
}

fn random_values(spec: &OpSpec, rng: &mut Rng) -> Vec<ParamValue> {
    spec.params
        .iter()
        .zip(spec.defaults())
        .map(|(p, d)| match &p.kind {
            ParamKind::Float { min, max, .. } => {
                let span = max - min;
                ParamValue::Float(rng.range_f32(min + 0.1 * span, max - 0.1 * span))
            }
            ParamKind::Colour { .. } => ParamValue::Colour([0; 3].map(|_| rng.range_f32(0.1, 0.9))),
            ParamKind::Keys { width, .. } => {
                let pos = [0.05, 0.4, 0.6, 0.95];
                ParamValue::Keys(
                    pos.iter()
                        .map(|&x| {
                            let mut k = vec![x];
                            k.extend((1..*width).map(|_| rng.range_f32(0.0, 1.0)));
                            k
                        })
                        .collect(),
                )
            }
            ParamKind::Seed => ParamValue::Seed(rng.below(1000)),
            _ => d,
        })
        .collect()
}

fn loss(spec: &'static OpSpec, values: &[ParamValue], inputs: &[Option<Image>], w: &[f32]) -> f64 {
    let refs: Vec<Option<&Image>> = inputs.iter().map(Option::as_ref).collect();
    let out = (spec.forward)(&P { spec, values }, &refs, N);
    out.data
        .iter()
        .zip(w)
        .map(|(a, b)| *a as f64 * *b as f64)
        .sum()
}

/// Central differences at two step sizes (`STEP * 10` and `STEP`): the larger
/// one is blurred less by f32 rounding, the smaller straddles fewer kinks; the
/// one closer to the adjoint is reported.
fn best_of(an: f64, fd: impl Fn(f64) -> f64) -> f64 {
    let (a, b) = (fd(10.0), fd(1.0));
    if rel_err(an, a) <= rel_err(an, b) {
        a
    } else {
        b
    }
}

fn rel_err(a: f64, f: f64) -> f64 {
    (a - f).abs() / a.abs().max(f.abs()).max(FLOOR)
}

/// Runs the check for one op with one setting of its enum params and input
/// kind; returns failures as messages.
fn check_once(
    spec: &'static OpSpec,
    rng: &mut Rng,
    fixed: &[(usize, ParamValue)],
    enums: &[(usize, usize)],
    any_kind: Kind,
    params: bool,
    tol: f64,
) -> Vec<String> {
    let mut values = random_values(spec, rng);
    for (i, v) in fixed {
        values[*i] = v.clone();
    }
    for &(i, c) in enums {
        values[i] = ParamValue::Enum(c);
    }
    let inputs: Vec<Option<Image>> = spec
        .inputs
        .iter()
        .map(|s| {
            let c = match s.kind {
                InKind::Grey => 1,
                InKind::Colour => 3,
                InKind::Any => any_kind.channels(),
            };
            Some(random_image(rng, c))
        })
        .collect();
    let refs: Vec<Option<&Image>> = inputs.iter().map(Option::as_ref).collect();
    let out = (spec.forward)(
        &P {
            spec,
            values: &values,
        },
        &refs,
        N,
    );
    let w: Vec<f32> = (0..out.data.len()).map(|_| rng.normal() as f32).collect();
    let d = Image {
        n: N,
        c: out.c,
        data: w.clone(),
    };
    let mut g = G::new(spec, &values);
    let din = (spec.adjoint)(
        &P {
            spec,
            values: &values,
        },
        &refs,
        &out,
        &d,
        &mut g,
    );
    let mut failures = Vec::new();
    let label = format!("op `{}` (enums {enums:?}, {})", spec.name, any_kind.name());

    for (pi, p) in spec.params.iter().enumerate().filter(|_| params) {
        let (diff_from, h) = match &p.kind {
            ParamKind::Float {
                min,
                max,
                diff: true,
                ..
            } => (0, STEP * (max - min) as f64),
            ParamKind::Colour { diff: true, .. } => (0, STEP),
            ParamKind::Keys { .. } => (1, STEP),
            _ => continue,
        };
        let len = values[pi].flat_len();
        let width = match &values[pi] {
            ParamValue::Keys(k) => k[0].len(),
            _ => len.max(1),
        };
        for k in 0..len {
            if k % width < diff_from {
                continue;
            }
            let an = g.d[g.offset(pi) + k];
            let fd = best_of(an, |step| {
                let mut plus = values.clone();
                let mut minus = values.clone();
                let x = values[pi].flat(k) as f64;
                plus[pi].set_flat(k, (x + h * step) as f32);
                minus[pi].set_flat(k, (x - h * step) as f32);
                let hh = (plus[pi].flat(k) - minus[pi].flat(k)) as f64;
                (loss(spec, &plus, &inputs, &w) - loss(spec, &minus, &inputs, &w)) / hh
            });
            if rel_err(an, fd) > tol {
                failures.push(format!(
                    "{label}: param `{}`[{k}]: adjoint {an:.5} vs fd {fd:.5}",
                    p.name
                ));
            }
        }
    }
    for (ii, inp) in inputs.iter().enumerate() {
        let Some(x) = inp else { continue };
        let dg = din[ii].as_ref();
        // Single entries: only the outputs that depend on that entry move, so
        // f32 rounding elsewhere cannot blur the difference, and a kink of a
        // clamp or min elsewhere in the image cannot be straddled.
        let dirs: Vec<Vec<(usize, f32)>> = (0..10)
            .map(|_| vec![(rng.below(x.data.len() as u64) as usize, 1.0)])
            .collect();
        for dir in dirs {
            let an: f64 = dg.map_or(0.0, |g| {
                dir.iter().map(|&(t, v)| g.data[t] as f64 * v as f64).sum()
            });
            let fd = best_of(an, |step| {
                let shifted = |s: f32| {
                    let mut ins = inputs.clone();
                    let img = ins[ii].as_mut().expect("connected");
                    for &(t, v) in &dir {
                        img.data[t] += s * v;
                    }
                    ins
                };
                let h = (STEP * step) as f32;
                (loss(spec, &values, &shifted(h), &w) - loss(spec, &values, &shifted(-h), &w))
                    / (2.0 * h as f64)
            });
            if rel_err(an, fd) > tol {
                let what = if dir.len() == 1 {
                    format!("entry {}", dir[0].0)
                } else {
                    "a random direction".into()
                };
                failures.push(format!(
                    "{label}: input `{}` along {what}: adjoint {an:.5} vs fd {fd:.5}",
                    spec.inputs[ii].name
                ));
            }
        }
    }
    failures
}

/// Checks `op` over several random points, every enum choice and both input
/// kinds, allowing `allowed_misses` failing points for ops whose output is
/// piecewise in their params (a difference straddling a kink is not the
/// derivative on either side). `constant` lists `(param, choice)` enum settings
/// whose output is piecewise constant in the params (e.g. a random value per
/// cell): their param gradient is zero almost everywhere, which differences
/// across the jumps cannot confirm, so only input gradients are checked there.
pub fn check_op(name: &str, allowed_misses: usize, constant: &[(usize, usize)], tol: f64) {
    check_op_with(name, &[], allowed_misses, constant, tol);
}

/// [`check_op`] with some params fixed to given values (integers and enums
/// otherwise keep their defaults), for settings the defaults do not reach.
pub fn check_op_with(
    name: &str,
    fixed: &[(usize, ParamValue)],
    allowed_misses: usize,
    constant: &[(usize, usize)],
    tol: f64,
) {
    let spec = find(name).unwrap_or_else(|| panic!("no op `{name}`"));
    let mut rng = Rng::new(crate::util::derive_seed(&[b"fd", name.as_bytes()]));
    let mut settings: Vec<Vec<(usize, usize)>> = vec![vec![]];
    for (i, p) in spec.params.iter().enumerate() {
        if let ParamKind::Enum { choices, .. } = &p.kind {
            settings.extend((1..choices.len()).map(|c| vec![(i, c)]));
        }
    }
    let kinds: &[Kind] = if spec.inputs.iter().any(|s| s.kind == InKind::Any) {
        &[Kind::Grey, Kind::Colour]
    } else {
        &[Kind::Grey]
    };
    let mut failures = Vec::new();
    let mut runs = 0;
    for s in &settings {
        for &k in kinds {
            for _ in 0..3 {
                runs += 1;
                let params = !s.iter().any(|e| constant.contains(e));
                failures.extend(check_once(spec, &mut rng, fixed, s, k, params, tol));
            }
        }
    }
    assert!(
        failures.len() <= allowed_misses,
        "{} of {runs} checks failed:\n{}",
        failures.len(),
        failures.join("\n")
    );
}

macro_rules! fd_tests {
    ($($op:ident: $misses:expr $(, constant $c:expr)? $(, tolerance $t:expr)?);* $(;)?) => {
        $(
            #[test]
            fn $op() {
                let tol = [TOLERANCE $(, $t)?];
                check_op(stringify!($op), $misses, &[$($c)?], tol[tol.len() - 1]);
            }
        )*
    };
}

// Allowed misses, with the reason for each op that has some: a difference
// step that straddles a kink measures neither side's derivative.
// - `blend`: add and subtract clamp at 0 and 1, overlay/min/max switch branch.
// - `levels`: clamps at the black and white points, move with `in_low`/`in_high`.
// - `radial_gradient`: the cone's rim (value 0) moves with `radius`/`centre`.
// - `warp`, `directional_warp`, `transform`: bilinear lookups are piecewise
//   linear in the sample position, which these params move across many pixels
//   at once; every difference straddles a few pixel-centre kinks, so their
//   param gradients are held to 3e-2 instead.
fd_tests! {
    uniform: 0;
    colour: 0;
    noise: 0;
    fbm: 0;
    cells: 0, constant (3, 3);
    white_noise: 0;
    bricks: 0, constant (6, 1);
    tiles: 0, constant (5, 1);
    stripes: 0;
    weave: 0;
    linear_gradient: 0;
    radial_gradient: 2;
    blend: 2;
    levels: 3;
    gamma: 0;
    curve: 0;
    invert: 0;
    gradient_map: 0;
    hsl: 0;
    histogram_scan: 0;
    to_grey: 0;
    to_colour: 0;
    blur: 0;
    warp: 2, tolerance 3e-2;
    directional_warp: 1, tolerance 3e-2;
    transform: 1, tolerance 3e-2;
    normal: 0;
}

/// Cells with more cells along v than along u (long cells): the distances are
/// measured in cell units, so the jitter gradient must follow the stretch.
#[test]
fn cells_stretched() {
    let spec = find("cells").expect("cells");
    let at = |name| spec.param_index(name).expect("param");
    check_op_with(
        "cells",
        &[
            (at("scale"), ParamValue::Int(5)),
            (at("scale_y"), ParamValue::Int(11)),
        ],
        0,
        &[(at("mode"), 3)],
        TOLERANCE,
    );
}

#[test]
fn every_op_has_a_check() {
    // The macro above lists ops by hand; this keeps it in step with the registry.
    let listed = include_str!("fd.rs");
    for op in super::OPS {
        assert!(
            listed.contains(&format!("    {}: ", op.name)),
            "op `{}` has no finite-difference test",
            op.name
        );
    }
}
