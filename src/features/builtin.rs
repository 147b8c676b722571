//! The built-in feature extractor: a fixed, seeded multi-scale bank of random
//! convolution filters with ReLU and an average-pooling pyramid. Random
//! convolutional networks are known to describe textures well (Ustyuzhaninov et
//! al., "Texture synthesis using shallow convolutional networks with random
//! filters", 2016), and this one needs no download, so matching and L_gram work
//! offline and in CI. Its output is deterministic forever: the weights come from
//! [`BUILTIN_SEED`] through the crate's own fixed generator.
//!
//! Each layer is a convolution, a ReLU and a 17x17 box blur; the blurred ReLU
//! responses are the layer's features (local "texture energy", as in classic
//! filter-bank texture descriptors), and the next layer starts from their 2x2
//! average pool. The blur matters for eq. 1, which compares feature maps pixel
//! by pixel: without it, two views of the same texture at different phases
//! differ more than a texture and a blurred, featureless one.
//!
//! | layer | input | filters | output resolution |
//! |---|---|---|---|
//! | `rf1` | image, normalised to about zero mean and unit range | 48 of 5x5 | 1 |
//! | `rf2` | avg-pool of `rf1` | 48 of 3x3 | 1/2 |
//! | `rf3` | avg-pool of `rf2` | 48 of 3x3 | 1/4 |
//! | `rf4` | avg-pool of `rf3` | 48 of 3x3 | 1/8 |

use super::net::{Conv, Network, Op, Trace};
use super::{FeatureError, FeatureExtractor};
use crate::imaging::Planar;
use crate::util::Rng;

/// The seed of the built-in filters. Changing it changes every cached match.
pub const BUILTIN_SEED: u64 = 0x7e55_f10b_0000_0001;

/// `(in channels, out channels, kernel size)` of the four convolutions.
const LAYERS: [(usize, usize, usize); 4] = [(3, 48, 5), (48, 48, 3), (48, 48, 3), (48, 48, 3)];

/// Radius of the box blur after each ReLU (a 17x17 window): eq. 1 compares
/// maps at random placements, so only local statistics can agree, and wider
/// windows make them steadier.
const ENERGY_RADIUS: usize = 8;

/// The built-in random-filter extractor.
#[derive(Debug, Clone)]
pub struct Builtin {
    net: Network,
    id: &'static str,
}

impl Default for Builtin {
    fn default() -> Self {
        Self::new()
    }
}

impl Builtin {
    /// The extractor (its filters are drawn from [`BUILTIN_SEED`]).
    pub fn new() -> Self {
        Self::build(true)
    }

    /// The same filters without the energy blurs: each layer's features are
    /// its rectified responses, and the next layer starts from their average
    /// pool, as in a plain random network. Every layer then describes the
    /// image's structure at its own scale (a blur in the trunk leaves the
    /// later layers only the slow variation of the first layer's energy),
    /// and whoever compares the maps chooses how far to pool them (see
    /// [`crate::features::matching::MatchParams::feature_window`]).
    pub fn unpooled() -> Self {
        Self::build(false)
    }

    fn build(energy_blur: bool) -> Self {
        let mut rng = Rng::new(BUILTIN_SEED);
        let mut ops = vec![Op::Normalize {
            mean: vec![0.5],
            std: vec![0.25],
        }];
        let mut taps = Vec::new();
        for (i, &(cin, cout, k)) in LAYERS.iter().enumerate() {
            if i > 0 {
                ops.push(Op::AvgPool2);
            }
            // He initialisation keeps activations at a similar scale through the
            // layers; biases spread the ReLU thresholds so that filters respond to
            // both faint and strong structure.
            let std = (2.0 / (cin * k * k) as f64).sqrt();
            let weight = (0..cout * cin * k * k)
                .map(|_| (rng.normal() * std) as f32)
                .collect();
            let bias = (0..cout).map(|_| (rng.normal() * 0.3) as f32).collect();
            ops.push(Op::Conv(Conv::new(cin, cout, k, weight, bias)));
            ops.push(Op::Relu);
            if energy_blur {
                ops.push(Op::BoxBlur(ENERGY_RADIUS));
            }
            taps.push((ops.len() - 1, format!("rf{}", i + 1)));
        }
        Self {
            net: Network {
                ops,
                taps,
                in_channels: 3,
            },
            id: if energy_blur {
                "builtin-random-filters-v3"
            } else {
                "builtin-random-filters-unpooled-v1"
            },
        }
    }
}

impl FeatureExtractor for Builtin {
    fn id(&self) -> &str {
        self.id
    }

    fn layer_names(&self) -> Vec<String> {
        self.net.taps.iter().map(|t| t.1.clone()).collect()
    }

    fn features(&self, image: &Planar) -> Result<Vec<Planar>, FeatureError> {
        self.net.features(image)
    }

    /// Each layer's blur averages over the mask's pixels only (see
    /// `Network::masked_features`).
    fn masked_features(&self, image: &Planar, mask: &Planar) -> Result<Vec<Planar>, FeatureError> {
        self.net.masked_features(image, mask)
    }

    fn forward(&self, image: &Planar) -> Result<Trace, FeatureError> {
        self.net.forward(image)
    }

    fn backward(&self, trace: &Trace, grads: &[Planar]) -> Result<Planar, FeatureError> {
        self.net.backward(trace, grads)
    }
}

#[cfg(test)]
mod tests {
    use super::super::net::tests::{check_directional_derivative, random_planar};
    use super::*;

    #[test]
    fn shapes_and_determinism() {
        let b = Builtin::new();
        let img = random_planar(3, 40, 24, 1);
        let maps = b.features(&img).unwrap();
        let shapes: Vec<_> = maps
            .iter()
            .map(|m| (m.channels, m.width, m.height))
            .collect();
        assert_eq!(
            shapes,
            [(48, 40, 24), (48, 20, 12), (48, 10, 6), (48, 5, 3)]
        );
        assert_eq!(Builtin::new().features(&img).unwrap(), maps);
        assert_eq!(b.forward(&img).unwrap().maps, maps);
        assert!(maps.iter().all(|m| m.data.iter().any(|&v| v > 0.0)));
        assert!(matches!(
            b.features(&random_planar(1, 40, 24, 1)),
            Err(FeatureError::Channels { .. })
        ));
        assert!(matches!(
            b.features(&random_planar(3, 4, 24, 1)),
            Err(FeatureError::TooSmall { .. })
        ));
    }

    #[test]
    fn backward_matches_finite_differences() {
        check_directional_derivative(&Builtin::new().net, &random_planar(3, 18, 16, 4), 5);
        check_directional_derivative(&Builtin::unpooled().net, &random_planar(3, 18, 16, 4), 6);
    }

    #[test]
    fn unpooled_features_are_the_responses_before_the_energy_blur() {
        // Same filters: the first layer of the blurred bank is the unpooled
        // first layer through the 17x17 box blur.
        let img = random_planar(3, 40, 24, 2);
        let (blurred, plain) = (Builtin::new(), Builtin::unpooled());
        assert_ne!(blurred.id(), plain.id());
        let (b, p) = (
            blurred.features(&img).unwrap(),
            plain.features(&img).unwrap(),
        );
        assert_eq!(
            p.iter()
                .map(|m| (m.channels, m.width, m.height))
                .collect::<Vec<_>>(),
            b.iter()
                .map(|m| (m.channels, m.width, m.height))
                .collect::<Vec<_>>()
        );
        let again = super::super::net::box_blur(&p[0], ENERGY_RADIUS);
        let worst = again
            .data
            .iter()
            .zip(&b[0].data)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max);
        assert!(worst < 1e-5, "{worst}");
        // Unblurred, the responses keep the image's pixel-scale structure.
        let spread = |m: &Planar| {
            let mean = m.data.iter().sum::<f32>() / m.data.len() as f32;
            m.data.iter().map(|v| (v - mean).powi(2)).sum::<f32>() / m.data.len() as f32
        };
        assert!(spread(&p[1]) > 2.0 * spread(&b[1]));
    }
}
