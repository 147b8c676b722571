//! The model-free segmenter of the `graphcut` matcher protocol: the part's
//! rendered mask `M_R`, registered onto the reference, refined on the
//! reference image itself by a colour-model graph cut in the manner of
//! GrabCut (Rother, Kolmogorov and Blake 2004).
//!
//! Per view, the rendered silhouette (every part) is registered onto the
//! reference's foreground ([`super::foreground`]) by [`register_shift`]; per
//! part, the shift is refined on the object's outline near the part. The
//! registered mask gives a trimap: eroded by `band`, sure foreground;
//! outside its dilation by `band`, sure background (the backdrop and the
//! other parts); between them, unknown. Foreground and background colour
//! models ([`ColourModel`]) are fitted to the registered mask and to the rest
//! of a window around it, and the unknown pixels are labelled by an exact
//! minimum cut ([`MaxFlow`]) of the energy: data terms `-ln p(colour)`, a
//! small cost for leaving the registered mask, and a contrast-sensitive Potts
//! term between 8-neighbours, `smoothness / distance * exp(-beta |dc|^2)`
//! with `beta = 1 / (2 <|dc|^2>)` over the window. The cut is iterated,
//! refitting the colour models to its labelling.
//!
//! No model is involved: the cut sees colours and edges only, so a part of
//! the same colour as its neighbour (two wooden pieces of one chair) keeps
//! about its registered outline, and a misalignment larger than `band` is
//! only corrected as far as the registration corrects it.

use image::{ImageBuffer, Luma, RgbImage};
use serde::{Deserialize, Serialize};

use super::align::{
    BACKDROP_TOLERANCE, DEFAULT_REGISTER_RANGE, Silhouettes, foreground, register_radius,
    register_shift, shifted,
};
use super::gmm::ColourModel;
use super::maxflow::MaxFlow;
use super::{ImagingError, Mask, Rect, bounding_box, dilate, erode, same_size};

/// Changes whenever the segmenter's masks change for the same inputs; part
/// of the `graphcut` service's cache identity.
pub const VERSION: u32 = 1;

/// Energies are scaled by this before they become integer capacities.
const SCALE: f64 = 256.0;

/// Data costs are clipped to this many nats, so one odd colour cannot
/// outweigh its neighbourhood without bound.
const MAX_DATA_COST: f64 = 40.0;

/// A view's part ids as `views.select` renders them (0 = background).
pub type PartIds = ImageBuffer<Luma<u16>, Vec<u16>>;

/// Parameters of the `graphcut` matcher; lengths are fractions of the image
/// width, so they mean the same at any resolution.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GraphcutParams {
    /// Largest shift of the whole silhouette tried, either way (default
    /// 0.047, 24 px at 512, as `masks.align`).
    pub register_range: f64,
    /// Largest further shift of one part, on the outline near it (default 0.01).
    pub part_range: f64,
    /// Half-width of the unknown band around the registered mask (default 0.012).
    pub band: f64,
    /// Margin of the window beyond the band, whose pixels the background
    /// colour model is fitted to (default 0.03).
    pub context: f64,
    /// Gaussians per colour model (default 5, as GrabCut).
    pub components: usize,
    /// Graph cuts, each after refitting the colour models; 0 answers the
    /// registered rendered mask itself (default 3).
    pub iterations: u32,
    /// Weight of the boundary term (default 50, as GrabCut).
    pub smoothness: f64,
    /// Cost, in nats per pixel, of labelling an unknown pixel otherwise than
    /// the registered mask does (default 0.5).
    pub prior: f64,
}

impl Default for GraphcutParams {
    fn default() -> Self {
        Self {
            register_range: f64::from(DEFAULT_REGISTER_RANGE),
            part_range: 0.01,
            band: 0.012,
            context: 0.03,
            components: 5,
            iterations: 3,
            smoothness: 50.0,
            prior: 0.5,
        }
    }
}

impl GraphcutParams {
    /// The first field out of range, with what it must be.
    pub fn check(&self) -> Result<(), (&'static str, &'static str)> {
        for (field, value) in [
            ("register_range", self.register_range),
            ("part_range", self.part_range),
            ("band", self.band),
            ("context", self.context),
        ] {
            if !(value.is_finite() && (0.0..=0.25).contains(&value)) {
                return Err((field, "must lie in [0, 0.25]"));
            }
        }
        if !(1..=10).contains(&self.components) {
            return Err(("components", "must lie in 1..=10"));
        }
        if self.iterations > 10 {
            return Err(("iterations", "must be at most 10"));
        }
        for (field, value) in [("smoothness", self.smoothness), ("prior", self.prior)] {
            if !(value.is_finite() && (0.0..=1000.0).contains(&value)) {
                return Err((field, "must lie in [0, 1000]"));
            }
        }
        Ok(())
    }
}

/// The rendered mask of the part with `id` (255 inside).
pub fn part_mask(ids: &PartIds, id: u16) -> Mask {
    Mask::from_fn(ids.width(), ids.height(), |x, y| {
        Luma([if ids.get_pixel(x, y).0[0] == id {
            255
        } else {
            0
        }])
    })
}

/// One view, ready to segment its parts: the reference, the render's part
/// ids, and the silhouette registration shared by every part.
#[derive(Debug, Clone)]
pub struct ViewCut {
    reference: RgbImage,
    ids: PartIds,
    params: GraphcutParams,
    /// The rendered silhouette, moved by `shift`.
    silhouette: Mask,
    /// Where the reference shows the object rather than its backdrop.
    seen: Mask,
    /// The whole silhouette's shift onto the reference.
    shift: (i32, i32),
}

impl ViewCut {
    /// Registers the view's rendered silhouette onto `reference`; both
    /// images must have the same size.
    pub fn new(
        ids: &PartIds,
        reference: &RgbImage,
        params: &GraphcutParams,
    ) -> Result<Self, ImagingError> {
        same_size("graphcut", ids.dimensions(), reference.dimensions())?;
        let (w, h) = ids.dimensions();
        let object = Mask::from_fn(w, h, |x, y| {
            Luma([if ids.get_pixel(x, y).0[0] > 0 { 255 } else { 0 }])
        });
        let seen = foreground(reference, BACKDROP_TOLERANCE);
        let radius = register_radius(params.register_range as f32, w);
        let shift = register_shift(&object, &seen, None, radius)?;
        Ok(Self {
            reference: reference.clone(),
            ids: ids.clone(),
            params: params.clone(),
            silhouette: shifted(&object, shift.0, shift.1),
            seen,
            shift,
        })
    }

    /// The whole silhouette's shift onto the reference.
    pub fn shift(&self) -> (i32, i32) {
        self.shift
    }

    /// The rendered mask of part `id` registered onto the reference: moved
    /// by the silhouette's shift, then by the shift that best fits the
    /// object's outline near the part. Returns the mask and its total shift.
    pub fn registered(&self, id: u16) -> Result<(Mask, (i32, i32)), ImagingError> {
        let (w, h) = self.ids.dimensions();
        let moved = shifted(&part_mask(&self.ids, id), self.shift.0, self.shift.1);
        let outline = Silhouettes {
            rendered: &self.silhouette,
            reference: &self.seen,
        };
        let radius = register_radius(self.params.part_range as f32, w);
        let (dx, dy) = register_shift(&moved, &Mask::new(w, h), Some(outline), radius)?;
        Ok((
            shifted(&moved, dx, dy),
            (self.shift.0 + dx, self.shift.1 + dy),
        ))
    }

    /// The part's mask on the reference: [`Self::registered`] refined by
    /// the graph cut (or as it is, with `iterations = 0`).
    pub fn segment(&self, id: u16) -> Result<Mask, ImagingError> {
        let (registered, _) = self.registered(id)?;
        Ok(refine(&self.reference, &registered, &self.params))
    }
}

/// The rectangle `rect` grown by `by` pixels each way, clipped to `w` x `h`.
fn grown(rect: Rect, by: u32, w: u32, h: u32) -> Rect {
    let x0 = rect.x.saturating_sub(by);
    let y0 = rect.y.saturating_sub(by);
    let x1 = (rect.x + rect.width + by).min(w);
    let y1 = (rect.y + rect.height + by).min(h);
    Rect {
        x: x0,
        y: y0,
        width: x1 - x0,
        height: y1 - y0,
    }
}

/// What the trimap says of a pixel.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Trimap {
    Background,
    Unknown,
    Foreground,
}

/// The 8-neighbourhood, each pair once: offset and the Potts weight's
/// `1 / distance`.
const NEIGHBOURS: [(i32, i32, f64); 4] = [
    (1, 0, 1.0),
    (0, 1, 1.0),
    (1, 1, std::f64::consts::FRAC_1_SQRT_2),
    (-1, 1, std::f64::consts::FRAC_1_SQRT_2),
];

/// `prior`, the registered mask of a part on `reference`, refined by the
/// iterated colour-model graph cut of the module docs. A mask of another
/// size than `reference`, or an empty one, is answered as it is.
pub fn refine(reference: &RgbImage, prior: &Mask, params: &GraphcutParams) -> Mask {
    let (w, h) = reference.dimensions();
    if params.iterations == 0 || prior.dimensions() != (w, h) {
        return prior.clone();
    }
    let Some(bbox) = bounding_box(prior) else {
        return prior.clone();
    };
    let px = |fraction: f64| (fraction * f64::from(w)).round().max(1.0) as u32;
    let band = px(params.band);
    let rect = grown(bbox, band + px(params.context), w, h);
    let (cw, ch) = (rect.width as usize, rect.height as usize);
    let local = Mask::from_fn(rect.width, rect.height, |x, y| {
        *prior.get_pixel(rect.x + x, rect.y + y)
    });
    let colours: Vec<[u8; 3]> = (0..ch)
        .flat_map(|y| (0..cw).map(move |x| (x, y)))
        .map(|(x, y)| reference.get_pixel(rect.x + x as u32, rect.y + y as u32).0)
        .collect();
    let sure = erode(&local, band);
    let maybe = dilate(&local, band);
    let trimap: Vec<Trimap> = (0..cw * ch)
        .map(|i| {
            if sure.as_raw()[i] >= 128 {
                Trimap::Foreground
            } else if maybe.as_raw()[i] >= 128 {
                Trimap::Unknown
            } else {
                Trimap::Background
            }
        })
        .collect();
    let inside: Vec<bool> = local.as_raw().iter().map(|&v| v >= 128).collect();

    // beta of the contrast term, from the window's mean squared neighbour difference.
    let at = |x: usize, y: usize| y * cw + x;
    let pairs = || {
        (0..ch).flat_map(move |y| {
            (0..cw).flat_map(move |x| {
                NEIGHBOURS.iter().filter_map(move |&(dx, dy, inv)| {
                    let (qx, qy) = (x as i32 + dx, y as i32 + dy);
                    (qx >= 0 && qy >= 0 && (qx as usize) < cw && (qy as usize) < ch)
                        .then(|| (at(x, y), at(qx as usize, qy as usize), inv))
                })
            })
        })
    };
    let diff2 = |p: usize, q: usize| -> f64 {
        (0..3)
            .map(|c| (f64::from(colours[p][c]) - f64::from(colours[q][c])).powi(2))
            .sum()
    };
    let (sum, count) = pairs().fold((0.0, 0usize), |(s, n), (p, q, _)| (s + diff2(p, q), n + 1));
    let mean = if count > 0 { sum / count as f64 } else { 0.0 };
    let beta = if mean > 0.0 { 0.5 / mean } else { 0.0 };
    let potts =
        |p: usize, q: usize, inv: f64| params.smoothness * inv * (-beta * diff2(p, q)).exp();

    let unknown: Vec<usize> = (0..cw * ch)
        .filter(|&i| trimap[i] == Trimap::Unknown)
        .collect();
    let mut node = vec![usize::MAX; cw * ch];
    for (n, &i) in unknown.iter().enumerate() {
        node[i] = n;
    }
    let mut labels: Vec<bool> = inside.clone();
    for _ in 0..params.iterations {
        let pick = |want: bool| -> Vec<[u8; 3]> {
            (0..cw * ch)
                .filter(|&i| labels[i] == want)
                .map(|i| colours[i])
                .collect()
        };
        let (Some(fg), Some(bg)) = (
            ColourModel::fit(&pick(true), params.components),
            ColourModel::fit(&pick(false), params.components),
        ) else {
            break;
        };
        let mut graph = MaxFlow::new(unknown.len());
        let cap = |x: f64| (x * SCALE).round() as i64;
        for (n, &i) in unknown.iter().enumerate() {
            let (cost_fg, cost_bg) = (fg.cost(colours[i]), bg.cost(colours[i]));
            let low = cost_fg.min(cost_bg);
            let mut to_fg = (cost_fg - low).min(MAX_DATA_COST);
            let mut to_bg = (cost_bg - low).min(MAX_DATA_COST);
            if inside[i] {
                to_bg += params.prior;
            } else {
                to_fg += params.prior;
            }
            // Source side is foreground: the source edge is cut when the
            // pixel goes to the background, and costs that labelling.
            graph.add_terminals(n, cap(to_bg), cap(to_fg));
        }
        for (p, q, inv) in pairs() {
            let (tp, tq) = (trimap[p], trimap[q]);
            if tp != Trimap::Unknown && tq != Trimap::Unknown {
                continue;
            }
            let weight = cap(potts(p, q, inv));
            match (tp, tq) {
                (Trimap::Unknown, Trimap::Unknown) => {
                    graph.add_edge(node[p], node[q], weight, weight)
                }
                (Trimap::Unknown, fixed) | (fixed, Trimap::Unknown) => {
                    let n = if tp == Trimap::Unknown {
                        node[p]
                    } else {
                        node[q]
                    };
                    if fixed == Trimap::Foreground {
                        graph.add_terminals(n, weight, 0);
                    } else {
                        graph.add_terminals(n, 0, weight);
                    }
                }
                _ => {}
            }
        }
        let cut = graph.solve();
        let mut changed = false;
        for (n, &i) in unknown.iter().enumerate() {
            changed |= labels[i] != cut.source_side[n];
            labels[i] = cut.source_side[n];
        }
        for (i, t) in trimap.iter().enumerate() {
            labels[i] = match t {
                Trimap::Foreground => true,
                Trimap::Background => false,
                Trimap::Unknown => labels[i],
            };
        }
        if !changed {
            break;
        }
    }
    let mut out = Mask::new(w, h);
    for y in 0..ch {
        for x in 0..cw {
            if labels[at(x, y)] {
                out.put_pixel(rect.x + x as u32, rect.y + y as u32, Luma([255]));
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::super::{iou, testutil};
    use super::*;
    use crate::util::Rng;
    use image::Rgb;

    /// A textured orange ellipse and a brown bar beside it on a grey
    /// backdrop, with pixel noise: the ellipse is part 1, the bar part 2.
    fn scene(seed: u64) -> (RgbImage, Mask) {
        let (w, h) = (128, 112);
        let shape = testutil::ellipses(w, h, &[(60.0, 56.0, 30.0, 22.0)]);
        let mut rng = Rng::new(seed);
        let image = RgbImage::from_fn(w, h, |x, y| {
            let n = (rng.next_f32() * 24.0) as u8;
            if shape.get_pixel(x, y).0[0] > 0 {
                let stripe = if (x / 4) % 2 == 0 { 0 } else { 30 };
                Rgb([220 - stripe, 120 + n, 40])
            } else if (96..104).contains(&x) && (30..90).contains(&y) {
                Rgb([90 + n, 60, 40])
            } else {
                Rgb([196 + n / 4, 198, 200])
            }
        });
        (image, shape)
    }

    #[test]
    fn the_cut_recovers_a_shape_from_a_shifted_and_dilated_prior() {
        for seed in 0..3 {
            let (image, truth) = scene(seed);
            // The prior: the shape 3 px off and 2 px too fat; the unknown
            // band (6 px) covers that error.
            let prior = dilate(&shifted(&truth, 3, -2), 2);
            let params = GraphcutParams {
                band: 6.0 / 128.0,
                ..Default::default()
            };
            let cut = refine(&image, &prior, &params);
            let (before, after) = (iou(&prior, &truth).unwrap(), iou(&cut, &truth).unwrap());
            assert!(
                after > before + 0.05 && after > 0.9,
                "seed {seed}: iou {before:.3} -> {after:.3}"
            );
        }
    }

    #[test]
    fn no_iterations_or_an_empty_prior_answer_the_prior() {
        let (image, truth) = scene(0);
        let prior = shifted(&truth, 3, 0);
        let none = GraphcutParams {
            iterations: 0,
            ..Default::default()
        };
        assert_eq!(refine(&image, &prior, &none), prior);
        let empty = Mask::new(128, 112);
        assert_eq!(refine(&image, &empty, &GraphcutParams::default()), empty);
    }

    #[test]
    fn views_register_the_silhouette_before_cutting() {
        let (image, truth) = scene(1);
        // The render: the same two parts, 4 px left and 3 px up of the reference.
        let bar = Mask::from_fn(128, 112, |x, y| {
            Luma([if (96..104).contains(&x) && (30..90).contains(&y) {
                255
            } else {
                0
            }])
        });
        let (rt, rb) = (shifted(&truth, -4, -3), shifted(&bar, -4, -3));
        let ids = PartIds::from_fn(128, 112, |x, y| {
            Luma([if rt.get_pixel(x, y).0[0] > 0 {
                1
            } else if rb.get_pixel(x, y).0[0] > 0 {
                2
            } else {
                0
            }])
        });
        let view = ViewCut::new(&ids, &image, &GraphcutParams::default()).unwrap();
        assert_eq!(view.shift(), (4, 3));
        let (registered, shift) = view.registered(1).unwrap();
        assert_eq!(shift, (4, 3));
        assert!(iou(&registered, &truth).unwrap() > 0.97);
        assert!(iou(&view.segment(1).unwrap(), &truth).unwrap() > 0.9);
        assert!(ViewCut::new(&ids, &RgbImage::new(5, 5), &GraphcutParams::default()).is_err());
    }

    #[test]
    fn the_service_table_is_checked_and_keyed() {
        use crate::services::{ServiceConfig, ServiceRole, connect_matcher};
        let parse = |text: &str| {
            ServiceConfig::from_table(
                "matcher",
                &toml::from_str(text).unwrap(),
                std::path::Path::new("."),
            )
        };
        let wide = parse("protocol = \"graphcut\"\nband = 0.02").unwrap();
        assert!(wide.check_role(ServiceRole::Matcher).is_ok());
        assert!(wide.check_role(ServiceRole::Diffusion).is_err());
        assert!(
            !wide.is_offline(),
            "a real segmentation, not a synthetic stand-in"
        );
        let plain = parse("protocol = \"graphcut\"").unwrap();
        assert_ne!(wide.identity(), plain.identity());
        assert_eq!(plain.identity()["version"], VERSION);
        assert_eq!(plain.identity()["params"]["iterations"], 3);
        let err = parse("protocol = \"graphcut\"\nband = 0.5").unwrap_err();
        assert_eq!(
            err.to_string(),
            "service `matcher`: field `band` must lie in [0, 0.25]"
        );
        let err = parse("protocol = \"graphcut\"\nbandwidth = 0.5").unwrap_err();
        assert!(
            err.to_string().contains("unknown field `bandwidth`"),
            "{err}"
        );
        let err = parse("protocol = \"graphcut\"\nmax_retries = 2").unwrap_err();
        assert!(err.to_string().contains("does not apply"), "{err}");
        // The stage builds it from the view's part ids, not `connect_matcher`.
        assert_eq!(
            connect_matcher(&plain).err().unwrap().class(),
            "bad-request"
        );
    }

    #[test]
    fn params_are_checked() {
        assert!(GraphcutParams::default().check().is_ok());
        let bad = GraphcutParams {
            band: -1.0,
            ..Default::default()
        };
        assert_eq!(bad.check().unwrap_err().0, "band");
        let bad = GraphcutParams {
            components: 0,
            ..Default::default()
        };
        assert_eq!(bad.check().unwrap_err().0, "components");
    }
}
