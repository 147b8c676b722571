//! Which of a graph's parameters a reference view can show.
//!
//! One reference under light the fit can only approximate shows a surface's
//! diffuse colour, but not its gloss, metalness or relief: a highlight or a
//! reflection depends on where the lights are, which the fit's room does not
//! know, so the fit matches one by blurring the material (a polished metal
//! turned rough, a metal's colour brightened to a reflection, a weave's
//! relief flattened or exaggerated). [`diffuse_shares`] measures, for each
//! parameter, how much of its effect on the maps shows as diffuse colour;
//! the fit moves each parameter at that fraction of its step.

use crate::material::graph::{Graph, Maps};

/// Side of the maps the parameters' effects are measured on.
const EFFECT_SIZE: usize = 32;

/// A normalised parameter's step when its effect is measured.
const EFFECT_STEP: f32 = 0.05;

/// For each normalised parameter of `graph`, the share in `[0, 1]` of its
/// effect on the maps (at the graph's current values) that is diffuse
/// colour: base colour where the surface is not metal. The rest is
/// roughness, metalness, normals and the base colour of metal. A parameter
/// that changes nothing counts as diffuse (it is free to move, and moving
/// it does nothing).
pub fn diffuse_shares(graph: &Graph) -> Vec<f32> {
    let start = graph.params();
    let base = graph.evaluate(EFFECT_SIZE);
    let mut probe = graph.clone();
    (0..start.len())
        .map(|k| {
            let mut values = start.clone();
            values[k] = if start[k] + EFFECT_STEP <= 1.0 {
                start[k] + EFFECT_STEP
            } else {
                start[k] - EFFECT_STEP
            };
            if probe.set_params(&values).is_err() {
                return 1.0;
            }
            let (diffuse, other) = map_effects(&base, &probe.evaluate(EFFECT_SIZE));
            let total = diffuse + other;
            if total > 1e-9 {
                (diffuse / total) as f32
            } else {
                1.0
            }
        })
        .collect()
}

/// Whether `graph`'s surface is mostly metal (mean metalness above one
/// half): what such a part shows is a reflection of lights the fit does not
/// know, which says nothing reliable about them either.
pub fn is_metal(graph: &Graph) -> bool {
    let maps = graph.evaluate(EFFECT_SIZE);
    let m = &maps.metallic.data;
    m.iter().map(|v| f64::from(*v)).sum::<f64>() > 0.5 * m.len() as f64
}

/// Mean absolute change from `a` to `b` of what shows as diffuse colour,
/// and of everything else (see [`diffuse_shares`]).
fn map_effects(a: &Maps, b: &Maps) -> (f64, f64) {
    let pixels = a.roughness.data.len();
    let (mut diffuse, mut other) = (0.0f64, 0.0f64);
    for i in 0..pixels {
        let metal = f64::from(a.metallic.data[i]);
        let colour = (0..3)
            .map(|c| f64::from((a.basecolor.data[3 * i + c] - b.basecolor.data[3 * i + c]).abs()))
            .sum::<f64>()
            / 3.0;
        let relief: f64 = (0..2)
            .map(|c| f64::from((a.normal.data[3 * i + c] - b.normal.data[3 * i + c]).abs()))
            .sum();
        diffuse += colour * (1.0 - metal);
        other += colour * metal
            + f64::from((a.roughness.data[i] - b.roughness.data[i]).abs())
            + f64::from((a.metallic.data[i] - b.metallic.data[i]).abs())
            + relief;
    }
    (diffuse / pixels as f64, other / pixels as f64)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::material::library::Library;

    fn shares(name: &str) -> Vec<(String, f32)> {
        let graph = Library::embedded()
            .unwrap()
            .get(name)
            .unwrap()
            .graph
            .clone();
        let names = graph.param_info().iter().map(|p| p.name.clone());
        names.zip(diffuse_shares(&graph)).collect()
    }

    #[test]
    fn a_metal_shows_nothing_diffuse() {
        let library = Library::embedded().unwrap();
        assert!(is_metal(&library.get("gold").unwrap().graph));
        assert!(!is_metal(&library.get("denim").unwrap().graph));
        let gold = shares("gold");
        assert!(!gold.is_empty());
        assert!(gold.iter().all(|(_, s)| *s < 0.05), "{gold:?}");
    }

    #[test]
    fn a_dielectric_shows_its_colour_but_not_its_gloss() {
        let share = |material: &str, param: &str| {
            let all = shares(material);
            all.iter()
                .find(|(n, _)| n == param)
                .unwrap_or_else(|| panic!("no `{param}` in {all:?}"))
                .1
        };
        for c in 0..3 {
            assert!(share("denim", &format!("colour6.colour[{c}]")) > 0.95);
        }
        // Cherry's roughness map is its `rough` levels node.
        assert!(share("cherry", "rough.out_low") < 0.05);
        assert!(share("cherry", "rough.out_high") < 0.05);
        assert!(
            shares("cherry")
                .iter()
                .all(|(_, s)| (0.0..=1.0).contains(s))
        );
    }
}
