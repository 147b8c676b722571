//! The pretrained VGG16/VGG19 convolution stack (Simonyan and Zisserman 2015),
//! read from a weights file the user points to, with ImageNet normalisation.
//!
//! The file holds torchvision's `features` module: tensors
//! `features.N.weight` (`cout x cin x 3 x 3`) and `features.N.bias`, N being
//! the index of the convolution in `torchvision.models.vgg16().features` (the
//! prefix `features.` may be left out). Save it from Python with
//! `safetensors.torch.save_file(vgg16(weights="IMAGENET1K_V1").features.state_dict(), "vgg16.safetensors")`
//! (torchvision publishes the weights; converted copies exist on model hubs),
//! or as an npz of numpy arrays under the same names. Channel widths are read
//! from the file, so any VGG-shaped stack loads.

use super::net::{Conv, Network, Op, Trace};
use super::weights::read_weights;
use super::{FeatureError, FeatureExtractor};
use crate::imaging::Planar;
use std::fmt;
use std::path::Path;

/// ImageNet channel means the VGG weights were trained with.
pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
/// ImageNet channel standard deviations the VGG weights were trained with.
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// Default layers: the last ReLU of each of the first four blocks, the
/// common choice for perceptual feature distances.
pub const DEFAULT_VGG_LAYERS: [&str; 4] = ["relu1_2", "relu2_2", "relu3_3", "relu4_3"];

/// VGG16 or VGG19.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum VggDepth {
    /// 13 convolutions.
    Vgg16,
    /// 16 convolutions.
    Vgg19,
}

impl fmt::Display for VggDepth {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Self::Vgg16 => "vgg16",
            Self::Vgg19 => "vgg19",
        })
    }
}

impl VggDepth {
    /// Convolutions per block.
    fn blocks(self) -> [usize; 5] {
        match self {
            Self::Vgg16 => [2, 2, 3, 3, 3],
            Self::Vgg19 => [2, 2, 4, 4, 4],
        }
    }

    /// `(torchvision index, name)` of every layer, in order.
    fn layers(self) -> Vec<(usize, String)> {
        let mut out = Vec::new();
        for (b, &convs) in self.blocks().iter().enumerate() {
            for c in 1..=convs {
                out.push((out.len(), format!("conv{}_{c}", b + 1)));
                out.push((out.len(), format!("relu{}_{c}", b + 1)));
            }
            out.push((out.len(), format!("pool{}", b + 1)));
        }
        out
    }
}

/// A pretrained VGG feature extractor.
#[derive(Debug, Clone)]
pub struct Vgg {
    net: Network,
    id: String,
}

impl Vgg {
    /// Loads the convolutions up to the deepest of `layers` from a weights file.
    pub fn load(path: &Path, depth: VggDepth, layers: &[&str]) -> Result<Self, FeatureError> {
        let all = depth.layers();
        let mut wanted = Vec::new();
        for name in layers {
            let found =
                all.iter()
                    .find(|(_, n)| n == name)
                    .ok_or_else(|| FeatureError::UnknownLayer {
                        name: name.to_string(),
                        known: all
                            .iter()
                            .map(|l| l.1.as_str())
                            .collect::<Vec<_>>()
                            .join(", "),
                    })?;
            wanted.push(found.0);
        }
        wanted.sort_unstable();
        wanted.dedup();
        let deepest = *wanted.last().ok_or_else(|| FeatureError::UnknownLayer {
            name: String::new(),
            known: "at least one layer".into(),
        })?;
        let tensors = read_weights(path)?;
        let fail = |reason: String| FeatureError::Weights {
            path: path.to_path_buf(),
            reason,
        };
        let get = |n: usize, what: &str| {
            tensors
                .get(&format!("features.{n}.{what}"))
                .or_else(|| tensors.get(&format!("{n}.{what}")))
                .ok_or_else(|| {
                    fail(format!(
                        "no tensor `features.{n}.{what}` (the {depth} layer `{}`)",
                        all[n].1
                    ))
                })
        };
        let mut ops = vec![Op::Normalize {
            mean: IMAGENET_MEAN.to_vec(),
            std: IMAGENET_STD.to_vec(),
        }];
        let mut taps = Vec::new();
        let mut channels = 3;
        let mut digest = sha2::Sha256::default();
        for (index, name) in &all[..=deepest] {
            if name.starts_with("conv") {
                let (w, b) = (get(*index, "weight")?, get(*index, "bias")?);
                let ok = w.shape.len() == 4
                    && w.shape[1] == channels
                    && w.shape[2] == 3
                    && w.shape[3] == 3;
                if !ok || b.shape != [w.shape[0]] {
                    return Err(fail(format!(
                        "layer `{name}` (`features.{index}`) has weight {:?} and bias {:?}, expected [cout, {channels}, 3, 3] and [cout]",
                        w.shape, b.shape
                    )));
                }
                use sha2::Digest;
                w.data
                    .iter()
                    .chain(&b.data)
                    .for_each(|v| digest.update(v.to_le_bytes()));
                channels = w.shape[0];
                ops.push(Op::Conv(Conv::new(
                    w.shape[1],
                    channels,
                    3,
                    w.data.clone(),
                    b.data.clone(),
                )));
            } else if name.starts_with("relu") {
                ops.push(Op::Relu);
            } else {
                ops.push(Op::MaxPool2);
            }
            if wanted.contains(index) {
                taps.push((ops.len() - 1, name.clone()));
            }
        }
        use sha2::Digest;
        let weights_digest = crate::util::hex(&digest.finalize()[..8]);
        let names: Vec<&str> = taps.iter().map(|t| t.1.as_str()).collect();
        Ok(Self {
            id: format!("{depth}:{}:{weights_digest}", names.join(",")),
            net: Network {
                ops,
                taps,
                in_channels: 3,
            },
        })
    }
}

impl FeatureExtractor for Vgg {
    fn id(&self) -> &str {
        &self.id
    }

    fn layer_names(&self) -> Vec<String> {
        self.net.taps.iter().map(|t| t.1.clone()).collect()
    }

    fn features(&self, image: &Planar) -> Result<Vec<Planar>, FeatureError> {
        self.net.features(image)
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
    use super::super::weights::Tensor;
    use super::super::weights::tests::{write_npz, write_safetensors};
    use super::*;
    use crate::util::Rng;

    /// A VGG16-shaped stack with narrow layers (widths 4, 4 | 6, 6 | 8, 8, 8),
    /// randomly initialised, under torchvision names.
    fn tiny_vgg16(seed: u64) -> Vec<(String, Tensor)> {
        let mut rng = Rng::new(seed);
        let widths = [
            (0, 3, 4),
            (2, 4, 4),
            (5, 4, 6),
            (7, 6, 6),
            (10, 6, 8),
            (12, 8, 8),
            (14, 8, 8),
        ];
        let mut out = Vec::new();
        for (index, cin, cout) in widths {
            let n = cout * cin * 9;
            let std = (2.0 / (cin * 9) as f64).sqrt();
            let w = (0..n).map(|_| (rng.normal() * std) as f32).collect();
            let b = (0..cout).map(|_| (rng.normal() * 0.1) as f32).collect();
            out.push((
                format!("features.{index}.weight"),
                Tensor {
                    shape: vec![cout, cin, 3, 3],
                    data: w,
                },
            ));
            out.push((
                format!("features.{index}.bias"),
                Tensor {
                    shape: vec![cout],
                    data: b,
                },
            ));
        }
        out
    }

    #[test]
    fn loads_both_formats_with_torchvision_names() {
        let dir = tempfile::tempdir().unwrap();
        let tensors = tiny_vgg16(1);
        let (st, npz) = (
            dir.path().join("vgg.safetensors"),
            dir.path().join("vgg.npz"),
        );
        write_safetensors(&st, &tensors);
        write_npz(&npz, &tensors);
        let layers = ["relu1_2", "relu2_2", "relu3_3"];
        let a = Vgg::load(&st, VggDepth::Vgg16, &layers).unwrap();
        let b = Vgg::load(&npz, VggDepth::Vgg16, &layers).unwrap();
        assert_eq!(a.id(), b.id());
        assert_eq!(a.layer_names(), layers);
        let img = random_planar(3, 32, 24, 2);
        let maps = a.features(&img).unwrap();
        assert_eq!(maps, b.features(&img).unwrap());
        let shapes: Vec<_> = maps
            .iter()
            .map(|m| (m.channels, m.width, m.height))
            .collect();
        assert_eq!(shapes, [(4, 32, 24), (6, 16, 12), (8, 8, 6)]);
        // The whole stack is 18 ops: normalise, then conv/relu pairs and two pools.
        assert_eq!(a.net.ops.len(), 1 + 2 * 7 + 2);
    }

    #[test]
    fn backward_matches_finite_differences() {
        let dir = tempfile::tempdir().unwrap();
        let st = dir.path().join("vgg.safetensors");
        write_safetensors(&st, &tiny_vgg16(3));
        let vgg = Vgg::load(&st, VggDepth::Vgg16, &["relu1_1", "relu2_2", "conv3_1"]).unwrap();
        check_directional_derivative(&vgg.net, &random_planar(3, 12, 12, 4), 6);
        let trace = vgg.forward(&random_planar(3, 12, 12, 4)).unwrap();
        assert!(matches!(
            vgg.backward(&trace, &trace.maps[..1]),
            Err(FeatureError::Gradients { .. })
        ));
    }

    #[test]
    fn missing_or_misshapen_layers_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let st = dir.path().join("vgg.safetensors");
        write_safetensors(&st, &tiny_vgg16(3));
        let e = Vgg::load(&st, VggDepth::Vgg16, &["relu4_1"])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("features.17.weight") && e.contains("conv4_1"),
            "{e}"
        );
        let e = Vgg::load(&st, VggDepth::Vgg16, &["relu9_9"])
            .unwrap_err()
            .to_string();
        assert!(e.contains("unknown layer `relu9_9`"), "{e}");
        let mut bad = tiny_vgg16(3);
        bad[2].1.shape = vec![4, 5, 3, 3];
        bad[2].1.data.resize(4 * 5 * 9, 0.0);
        write_safetensors(&st, &bad);
        let e = Vgg::load(&st, VggDepth::Vgg16, &["relu1_2"])
            .unwrap_err()
            .to_string();
        assert!(e.contains("conv1_2") && e.contains("[4, 5, 3, 3]"), "{e}");
    }
}
