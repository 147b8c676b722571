//! The self-fit: perturb a material's differentiable parameters, then recover
//! them by gradient descent (Adam) on the difference between exemplar renders.
//! It exercises every adjoint end to end: render -> maps -> graph -> params.
//!
//! The loss is the mean squared error summed over a small image pyramid (full,
//! 1/2, 1/4, 1/8 size): the coarse levels give structural parameters (sizes,
//! positions) a wide basin, the fine level pins the details.

use super::graph::Graph;
use super::image::Image;
use super::ops::spatial::{downsample, downsample_adjoint};
use crate::render::exemplar::{ExemplarLight, render_exemplar, render_exemplar_adjoint};
use crate::util::Rng;

/// Settings of a self-fit.
#[derive(Debug, Clone)]
pub struct FitOptions {
    /// Each normalised param starts up to this far from its true value.
    pub perturb: f32,
    /// Adam steps.
    pub iters: usize,
    /// Side of the renders compared.
    pub size: usize,
    /// Adam step size, in normalised units.
    pub learning_rate: f32,
    /// Seed of the perturbation.
    pub seed: u64,
}

impl Default for FitOptions {
    fn default() -> Self {
        Self {
            perturb: 0.2,
            iters: 200,
            size: 128,
            learning_rate: 0.02,
            seed: 0,
        }
    }
}

/// How a self-fit went.
#[derive(Debug, Clone)]
pub struct FitReport {
    /// Loss at the perturbed start.
    pub initial_loss: f64,
    /// Lowest loss reached.
    pub best_loss: f64,
    /// Loss of every iteration.
    pub losses: Vec<f64>,
    /// Mean absolute normalised param error at the start and at the best loss.
    pub initial_param_error: f64,
    pub best_param_error: f64,
}

impl FitReport {
    /// initial / best loss (infinite when the best loss reached 0).
    pub fn reduction(&self) -> f64 {
        if self.best_loss > 0.0 {
            self.initial_loss / self.best_loss
        } else {
            f64::INFINITY
        }
    }
}

/// Number of pyramid levels below full size in the loss.
const PYRAMID_LEVELS: usize = 3;

/// The pyramid MSE between `img` and `target` and its gradient w.r.t. `img`.
pub fn pyramid_loss(img: &Image, target: &Image) -> (f64, Image) {
    let mut a = vec![img.clone()];
    let mut b = vec![target.clone()];
    while a.len() <= PYRAMID_LEVELS && a[a.len() - 1].n % 2 == 0 && a[a.len() - 1].n >= 8 {
        let (x, y) = (downsample(&a[a.len() - 1]), downsample(&b[b.len() - 1]));
        a.push(x);
        b.push(y);
    }
    let mut loss = 0.0;
    let mut grads: Vec<Image> = Vec::new();
    for (x, y) in a.iter().zip(&b) {
        let count = x.data.len() as f64;
        let mut g = Image::zeros(x.n, x.c);
        for ((gv, xv), yv) in g.data.iter_mut().zip(&x.data).zip(&y.data) {
            let d = (*xv - *yv) as f64;
            loss += d * d / count;
            *gv = (2.0 * d / count) as f32;
        }
        grads.push(g);
    }
    let mut g = grads.pop().expect("one level at least");
    while let Some(mut finer) = grads.pop() {
        finer.add_assign(&downsample_adjoint(&g));
        g = finer;
    }
    (loss, g)
}

/// Loss and normalised-param gradient of `graph` against a target exemplar.
pub fn loss_and_grad(graph: &Graph, target: &Image, light: &ExemplarLight) -> (f64, Vec<f32>) {
    let (maps, tape) = graph.evaluate_with_tape(target.n);
    let img = render_exemplar(&maps, light);
    let (loss, d_img) = pyramid_loss(&img, target);
    let d_maps = render_exemplar_adjoint(&maps, light, &d_img);
    (loss, graph.backward(&tape, &d_maps))
}

/// Perturbs `truth`'s params and fits them back; `log(iter, loss, param_error)`
/// is called every iteration.
pub fn self_fit(
    truth: &Graph,
    opts: &FitOptions,
    mut log: impl FnMut(usize, f64, f64),
) -> FitReport {
    let light = ExemplarLight::default();
    let target = render_exemplar(&truth.evaluate(opts.size), &light);
    let goal = truth.params();
    let mut rng = Rng::new(opts.seed);
    let mut p: Vec<f32> = goal
        .iter()
        .map(|&t| (t + rng.range_f32(-opts.perturb, opts.perturb)).clamp(0.0, 1.0))
        .collect();
    let err = |p: &[f32]| {
        if p.is_empty() {
            0.0
        } else {
            p.iter()
                .zip(&goal)
                .map(|(a, b)| (a - b).abs() as f64)
                .sum::<f64>()
                / p.len() as f64
        }
    };
    let mut graph = truth.clone();
    let (b1, b2, eps) = (0.9f32, 0.999f32, 1e-8f32);
    let mut m = vec![0.0f32; p.len()];
    let mut v = vec![0.0f32; p.len()];
    let mut report = FitReport {
        initial_loss: 0.0,
        best_loss: f64::INFINITY,
        losses: Vec::with_capacity(opts.iters),
        initial_param_error: err(&p),
        best_param_error: err(&p),
    };
    for it in 0..opts.iters.max(1) {
        graph.set_params(&p).expect("same graph, same param count");
        let (loss, g) = loss_and_grad(&graph, &target, &light);
        if it == 0 {
            report.initial_loss = loss;
        }
        if loss < report.best_loss {
            report.best_loss = loss;
            report.best_param_error = err(&p);
        }
        report.losses.push(loss);
        log(it, loss, err(&p));
        let t = (it + 1) as i32;
        // Linear decay to a tenth: big steps to find the basin, small ones to settle.
        let lr = opts.learning_rate * (1.0 - 0.9 * it as f32 / opts.iters.max(1) as f32);
        for k in 0..p.len() {
            m[k] = b1 * m[k] + (1.0 - b1) * g[k];
            v[k] = b2 * v[k] + (1.0 - b2) * g[k] * g[k];
            let mh = m[k] / (1.0 - b1.powi(t));
            let vh = v[k] / (1.0 - b2.powi(t));
            p[k] = (p[k] - lr * mh / (vh.sqrt() + eps)).clamp(0.0, 1.0);
        }
    }
    report
}
