//! Candidate cameras and the paper's adaptive view selection (appendix "Camera
//! Views Selection").
//!
//! Candidates: `azimuths` cameras evenly spaced around each of the elevation
//! rings, looking at the centre of the mesh's bounding sphere from a distance at
//! which the sphere fits the field of view. Azimuth 0 is the front (+Z), and
//! azimuths grow towards +X (counter-clockwise seen from above).
//!
//! Selection, over a matrix of part pixel counts (`counts[part][view]`, from the
//! rendered masks M_R), is [`select_views`]: the front view of the larger
//! elevation first; then (1) "unavoidable" views for parts below the threshold
//! in every other view, (2) a minimum set of further views giving every
//! remaining part the threshold, and (3) their union. Each part is then assigned
//! exactly one selected view.

use serde::{Deserialize, Serialize};

use glam::Vec3;

use super::camera::Camera;
use super::error::GeometryError;

/// Pixel threshold per part (appendix "Camera Views Selection").
pub const DEFAULT_PIXEL_THRESHOLD: u64 = 500;

/// Camera elevations in degrees. The paper uses two rings but does not give
/// their angles; 15 and 45 degrees see furniture from a seated and a standing
/// eye height.
pub const DEFAULT_ELEVATIONS_DEG: [f32; 2] = [15.0, 45.0];

/// Cameras per ring (the paper's `n` is not given; 8 is every 45 degrees).
pub const DEFAULT_AZIMUTHS: u32 = 8;

/// Vertical field of view in degrees (our choice: little perspective
/// distortion, which keeps generated references plausible).
pub const DEFAULT_FOV_DEG: f32 = 40.0;

/// Image size: Stable Diffusion 1.5's native resolution, which the threshold
/// of 500 pixels is relative to.
pub const DEFAULT_RESOLUTION: u32 = 512;

/// The bounding sphere fills this fraction of the field of view.
pub const DEFAULT_FILL: f32 = 0.95;

/// The candidate camera grid.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ViewGrid {
    /// Elevation of each ring, degrees above the horizon, in `(-90, 90)`.
    pub elevations_deg: Vec<f32>,
    /// Cameras per ring.
    pub azimuths: u32,
    /// Vertical (and, for square images, horizontal) field of view, degrees.
    pub fov_deg: f32,
    /// Width and height of the square images.
    pub resolution: u32,
    /// Fraction of the field of view the bounding sphere fills, in `(0, 1]`.
    pub fill: f32,
}

impl Default for ViewGrid {
    fn default() -> Self {
        ViewGrid {
            elevations_deg: DEFAULT_ELEVATIONS_DEG.to_vec(),
            azimuths: DEFAULT_AZIMUTHS,
            fov_deg: DEFAULT_FOV_DEG,
            resolution: DEFAULT_RESOLUTION,
            fill: DEFAULT_FILL,
        }
    }
}

/// One candidate camera.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct CandidateView {
    /// Index among the candidates: `ring * azimuths + azimuth_step`.
    pub index: usize,
    pub elevation_deg: f32,
    pub azimuth_deg: f32,
    pub camera: Camera,
}

impl ViewGrid {
    /// Checks the grid, naming the bad parameter.
    pub fn validate(&self) -> Result<(), GeometryError> {
        if self.elevations_deg.is_empty() {
            return Err(GeometryError::param(
                "elevations",
                "at least one elevation is needed",
            ));
        }
        if let Some(e) = self
            .elevations_deg
            .iter()
            .find(|e| e.is_nan() || e.abs() >= 90.0)
        {
            return Err(GeometryError::param(
                "elevations",
                format!("{e} is not strictly between -90 and 90 degrees"),
            ));
        }
        if self.azimuths == 0 {
            return Err(GeometryError::param(
                "azimuths",
                "at least one azimuth is needed",
            ));
        }
        if !(self.fov_deg > 0.0 && self.fov_deg < 180.0) {
            return Err(GeometryError::param(
                "fov",
                format!("{} is not in (0, 180) degrees", self.fov_deg),
            ));
        }
        if self.resolution == 0 || self.resolution > 16384 {
            return Err(GeometryError::param(
                "resolution",
                format!("{} is not in 1..=16384", self.resolution),
            ));
        }
        if !(self.fill > 0.0 && self.fill <= 1.0) {
            return Err(GeometryError::param(
                "fill",
                format!("{} is not in (0, 1]", self.fill),
            ));
        }
        Ok(())
    }

    /// The candidate cameras around a bounding sphere.
    pub fn candidates(
        &self,
        center: Vec3,
        radius: f32,
    ) -> Result<Vec<CandidateView>, GeometryError> {
        self.validate()?;
        let radius = if radius > 0.0 { radius } else { 1.0 };
        let half_fov = (self.fov_deg * 0.5).to_radians();
        // The sphere subtends `fill` of the field of view: sin(angular radius) = r / d.
        let distance = radius / (half_fov * self.fill).sin();
        let mut views = Vec::new();
        for &elevation in &self.elevations_deg {
            for step in 0..self.azimuths {
                let azimuth = 360.0 * step as f32 / self.azimuths as f32;
                let (el, az) = (elevation.to_radians(), azimuth.to_radians());
                let direction = Vec3::new(el.cos() * az.sin(), el.sin(), el.cos() * az.cos());
                views.push(CandidateView {
                    index: views.len(),
                    elevation_deg: elevation,
                    azimuth_deg: azimuth,
                    camera: Camera::look_at(
                        center + direction * distance,
                        center,
                        self.fov_deg,
                        self.resolution,
                        self.resolution,
                    ),
                });
            }
        }
        Ok(views)
    }

    /// The index of the front view (azimuth 0) of the largest elevation.
    pub fn front_index(&self) -> usize {
        let ring = self
            .elevations_deg
            .iter()
            .enumerate()
            .fold(0, |best, (i, e)| {
                if *e > self.elevations_deg[best] {
                    i
                } else {
                    best
                }
            });
        ring * self.azimuths as usize
    }
}

/// How well a part is covered by its assigned view.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Coverage {
    /// At least the threshold.
    Ok,
    /// Visible, but under the threshold in every candidate view.
    BelowThreshold,
    /// Not visible in any candidate view.
    Invisible,
}

/// The view a part was assigned.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Assignment {
    /// Candidate index; `None` when the part is invisible.
    pub view: Option<usize>,
    /// The part's pixels in that view.
    pub pixels: u64,
    pub coverage: Coverage,
}

/// The outcome of [`select_views`].
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Selection {
    pub front: usize,
    /// Step 1: views added for parts below the threshold everywhere else.
    pub unavoidable: Vec<usize>,
    /// Step 2: the minimum set of further views covering the remaining parts.
    pub cover: Vec<usize>,
    /// Step 3: the union, front first, then by index.
    pub views: Vec<usize>,
    /// Per part, its one view.
    pub parts: Vec<Assignment>,
}

/// The appendix's three-step selection over `counts[part][view]` (see the
/// module docs). Where the paper is loose, this is what it does:
/// - step 1 looks at the best of the other `2n - 1` views, as the paper says,
///   but picks the part's best view overall, so a part seen best from the front
///   adds no view;
/// - step 2 covers only parts not already given the threshold by the front or a
///   step-1 view, with the fewest extra views; among equally small sets it takes
///   the one giving the remaining parts the most pixels (each in its best chosen
///   view), then the lowest indices;
/// - step 3 is the union (the paper's text says "intersection", which would
///   drop views the earlier steps needed);
/// - each part gets the front view if it has the threshold there, else its
///   best selected view (ties go to the lower index).
pub fn select_views(counts: &[Vec<u64>], front: usize, threshold: u64) -> Selection {
    let view_count = counts
        .iter()
        .map(Vec::len)
        .max()
        .unwrap_or(0)
        .max(front + 1);
    let count = |p: usize, v: usize| counts[p].get(v).copied().unwrap_or(0);
    let best_view = |p: usize, views: &mut dyn Iterator<Item = usize>| {
        views.fold(None, |best: Option<usize>, v| match best {
            Some(b) if count(p, b) >= count(p, v) => Some(b),
            _ => Some(v),
        })
    };
    let below_at_front: Vec<usize> = (0..counts.len())
        .filter(|&p| count(p, front) < threshold)
        .collect();

    // Step 1: unavoidable views.
    let mut unavoidable = Vec::new();
    for &p in &below_at_front {
        let others_best = (0..view_count)
            .filter(|&v| v != front)
            .map(|v| count(p, v))
            .max()
            .unwrap_or(0);
        if others_best >= threshold {
            continue;
        }
        let Some(best) = best_view(p, &mut std::iter::once(front).chain(0..view_count)) else {
            continue;
        };
        if count(p, best) > 0 && best != front && !unavoidable.contains(&best) {
            unavoidable.push(best);
        }
    }
    unavoidable.sort_unstable();

    // Step 2: a minimum cover of the parts still below the threshold.
    let chosen: Vec<usize> = std::iter::once(front)
        .chain(unavoidable.iter().copied())
        .collect();
    let remaining: Vec<usize> = below_at_front
        .iter()
        .copied()
        .filter(|&p| (0..view_count).any(|v| v != front && count(p, v) >= threshold))
        .filter(|&p| !chosen.iter().any(|&v| count(p, v) >= threshold))
        .collect();
    let candidates: Vec<usize> = (0..view_count)
        .filter(|v| !chosen.contains(v))
        .filter(|&v| remaining.iter().any(|&p| count(p, v) >= threshold))
        .collect();
    let mut cover = minimum_cover(&remaining, &candidates, &count, threshold);
    cover.sort_unstable();

    // Step 3: the union.
    let mut views = vec![front];
    for &v in unavoidable.iter().chain(&cover) {
        if !views.contains(&v) {
            views.push(v);
        }
    }
    views[1..].sort_unstable();

    let parts = (0..counts.len())
        .map(|p| {
            let view = if count(p, front) >= threshold {
                Some(front)
            } else {
                let mut by_index = views.clone();
                by_index.sort_unstable();
                best_view(p, &mut by_index.into_iter()).filter(|&v| count(p, v) > 0)
            };
            let pixels = view.map_or(0, |v| count(p, v));
            let coverage = match view {
                None => Coverage::Invisible,
                Some(_) if pixels >= threshold => Coverage::Ok,
                Some(_) => Coverage::BelowThreshold,
            };
            Assignment {
                view,
                pixels,
                coverage,
            }
        })
        .collect();
    Selection {
        front,
        unavoidable,
        cover,
        views,
        parts,
    }
}

/// Search budget of the exact cover (nodes visited); beyond it the best cover
/// found so far is kept. Never reached for the tens of candidates used here.
const COVER_SEARCH_BUDGET: usize = 2_000_000;

/// The smallest set of `candidates` in which every part of `parts` has at least
/// `threshold` pixels; ties broken by total pixels, then lowest indices. Exact
/// branch and bound: branch on the part with the fewest covering views.
fn minimum_cover(
    parts: &[usize],
    candidates: &[usize],
    count: &dyn Fn(usize, usize) -> u64,
    threshold: u64,
) -> Vec<usize> {
    if parts.is_empty() {
        return Vec::new();
    }
    // covers[c] = bitset of parts (positions in `parts`) candidate c covers.
    let words = parts.len().div_ceil(64);
    let covers: Vec<Vec<u64>> = candidates
        .iter()
        .map(|&v| {
            let mut bits = vec![0u64; words];
            for (i, &p) in parts.iter().enumerate() {
                if count(p, v) >= threshold {
                    bits[i / 64] |= 1 << (i % 64);
                }
            }
            bits
        })
        .collect();
    let score = |set: &[usize]| -> u64 {
        parts
            .iter()
            .map(|&p| {
                set.iter()
                    .map(|&c| count(p, candidates[c]))
                    .max()
                    .unwrap_or(0)
            })
            .sum()
    };
    let better = |a: &[usize], b: &[usize]| -> bool {
        if a.len() != b.len() {
            return a.len() < b.len();
        }
        let (sa, sb) = (score(a), score(b));
        if sa != sb {
            return sa > sb;
        }
        let mut a = a.iter().map(|&c| candidates[c]).collect::<Vec<_>>();
        let mut b = b.iter().map(|&c| candidates[c]).collect::<Vec<_>>();
        a.sort_unstable();
        b.sort_unstable();
        a < b
    };

    struct Search<'a> {
        covers: &'a [Vec<u64>],
        words: usize,
        part_count: usize,
        best: Vec<usize>,
        visited: usize,
    }
    impl Search<'_> {
        fn run(
            &mut self,
            chosen: &mut Vec<usize>,
            covered: &[u64],
            better: &dyn Fn(&[usize], &[usize]) -> bool,
        ) {
            self.visited += 1;
            if self.visited > COVER_SEARCH_BUDGET {
                return;
            }
            // The uncovered part with the fewest options.
            let mut pick: Option<(usize, usize)> = None;
            for i in 0..self.part_count {
                if covered[i / 64] >> (i % 64) & 1 == 1 {
                    continue;
                }
                let options = self
                    .covers
                    .iter()
                    .filter(|c| c[i / 64] >> (i % 64) & 1 == 1)
                    .count();
                if pick.is_none_or(|(_, o)| options < o) {
                    pick = Some((i, options));
                }
            }
            let Some((part, _)) = pick else {
                if better(chosen, &self.best) {
                    self.best = chosen.clone();
                }
                return;
            };
            // One more view cannot beat a best cover of this size or smaller.
            if chosen.len() + 1 > self.best.len() {
                return;
            }
            for c in 0..self.covers.len() {
                if self.covers[c][part / 64] >> (part % 64) & 1 == 0 || chosen.contains(&c) {
                    continue;
                }
                let next: Vec<u64> = (0..self.words)
                    .map(|w| covered[w] | self.covers[c][w])
                    .collect();
                chosen.push(c);
                self.run(chosen, &next, better);
                chosen.pop();
            }
        }
    }

    // Start from the greedy cover, so a cover is known before the search ends.
    let mut greedy = Vec::new();
    let mut covered = vec![0u64; words];
    let full = |covered: &[u64]| (0..parts.len()).all(|i| covered[i / 64] >> (i % 64) & 1 == 1);
    while !full(&covered) {
        let gain = |c: usize| {
            (0..words)
                .map(|w| (covers[c][w] & !covered[w]).count_ones())
                .sum::<u32>()
        };
        let Some(c) = (0..covers.len())
            .filter(|&c| gain(c) > 0)
            .max_by_key(|&c| (gain(c), std::cmp::Reverse(c)))
        else {
            break; // Unreachable: every remaining part has a covering candidate.
        };
        greedy.push(c);
        for w in 0..words {
            covered[w] |= covers[c][w];
        }
    }
    let mut search = Search {
        covers: &covers,
        words,
        part_count: parts.len(),
        best: greedy,
        visited: 0,
    };
    search.run(&mut Vec::new(), &vec![0u64; words], &better);
    search.best.into_iter().map(|c| candidates[c]).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::util::Rng;

    const T: u64 = DEFAULT_PIXEL_THRESHOLD;

    #[test]
    fn front_alone_when_it_shows_every_part() {
        let counts = vec![vec![900, 0, 5000], vec![600, 700, 0]];
        let s = select_views(&counts, 0, T);
        assert_eq!(s.views, [0]);
        assert!(
            s.parts
                .iter()
                .all(|a| a.view == Some(0) && a.coverage == Coverage::Ok)
        );
    }

    #[test]
    fn unavoidable_view_is_taken_for_a_part_too_small_everywhere() {
        // Part 1 never reaches 500; its best view is 2 (300 pixels).
        let counts = vec![vec![800, 100, 900, 50], vec![40, 120, 300, 10]];
        let s = select_views(&counts, 0, T);
        assert_eq!(s.unavoidable, [2]);
        assert!(s.cover.is_empty());
        assert_eq!(s.views, [0, 2]);
        assert_eq!(s.parts[0].view, Some(0));
        assert_eq!(
            s.parts[1],
            Assignment {
                view: Some(2),
                pixels: 300,
                coverage: Coverage::BelowThreshold
            }
        );
        // Best seen from the front: no view is added for it.
        let counts = vec![vec![400, 300, 200]];
        let s = select_views(&counts, 0, T);
        assert_eq!(s.views, [0]);
        assert_eq!(s.parts[0].coverage, Coverage::BelowThreshold);
    }

    #[test]
    fn invisible_parts_are_reported_not_assigned() {
        let counts = vec![vec![800, 0, 0], vec![0, 0, 0]];
        let s = select_views(&counts, 0, T);
        assert_eq!(s.views, [0]);
        assert_eq!(
            s.parts[1],
            Assignment {
                view: None,
                pixels: 0,
                coverage: Coverage::Invisible
            }
        );
    }

    #[test]
    fn cover_is_minimal_where_greedy_is_not() {
        // Six parts invisible from the front (view 0). Greedy takes view 1 (four
        // parts) and then needs two more; views 2 and 3 cover all six.
        let on = 1000;
        let counts: Vec<Vec<u64>> = (0..6)
            .map(|p| {
                let v1 = [0, 1, 2, 3].contains(&p);
                let v2 = [0, 2, 4].contains(&p);
                let v3 = [1, 3, 5].contains(&p);
                vec![
                    0,
                    if v1 { on + 50 } else { 0 },
                    if v2 { on } else { 0 },
                    if v3 { on } else { 0 },
                ]
            })
            .collect();
        let s = select_views(&counts, 0, T);
        assert_eq!(s.cover, [2, 3]);
        assert_eq!(s.views, [0, 2, 3]);
        assert!(
            s.parts
                .iter()
                .all(|a| a.coverage == Coverage::Ok && a.view != Some(0))
        );
    }

    #[test]
    fn ties_between_minimum_covers_go_to_more_pixels() {
        // Views 1 and 2 each cover the one remaining part; 2 shows more of it.
        let counts = vec![vec![900, 0, 0], vec![10, 600, 2000]];
        let s = select_views(&counts, 0, T);
        assert_eq!(s.cover, [2]);
        assert_eq!(s.parts[1].pixels, 2000);
    }

    #[test]
    fn selection_is_the_union_of_the_three_steps() {
        // Part 0: fine at the front. Part 1: unavoidable, best in view 4.
        // Parts 2, 3: need the cover; view 4 already gives part 2 the threshold,
        // so only part 3 needs a cover view (5).
        let counts = vec![
            vec![700, 0, 0, 0, 0, 0],
            vec![0, 0, 0, 0, 450, 100],
            vec![0, 600, 0, 0, 550, 0],
            vec![0, 0, 0, 0, 0, 800],
        ];
        let s = select_views(&counts, 0, T);
        assert_eq!(s.unavoidable, [4]);
        assert_eq!(s.cover, [5]);
        assert_eq!(s.views, [0, 4, 5]);
        let views: Vec<Option<usize>> = s.parts.iter().map(|a| a.view).collect();
        assert_eq!(views, [Some(0), Some(4), Some(4), Some(5)]);
    }

    #[test]
    fn cover_size_matches_brute_force_on_random_matrices() {
        let mut rng = Rng::new(9);
        for _ in 0..200 {
            let (parts, views) = (1 + rng.below(7) as usize, 2 + rng.below(9) as usize);
            let counts: Vec<Vec<u64>> = (0..parts)
                .map(|_| {
                    (0..views)
                        .map(|_| {
                            if rng.next_f32() < 0.3 {
                                rng.below(2000)
                            } else {
                                0
                            }
                        })
                        .collect()
                })
                .collect();
            let s = select_views(&counts, 0, T);
            // Oracle: the smallest number of extra views (beyond front and
            // step 1) after which every part that can reach the threshold does.
            let base: Vec<usize> = std::iter::once(0)
                .chain(s.unavoidable.iter().copied())
                .collect();
            let needs = |p: usize| (1..views).any(|v| counts[p][v] >= T) && counts[p][0] < T;
            let ok = |set: &[usize]| {
                (0..parts)
                    .filter(|&p| needs(p))
                    .all(|p| set.iter().any(|&v| counts[p][v] >= T))
            };
            let mut best = usize::MAX;
            for mask in 0u32..1 << views {
                let extra: Vec<usize> = (0..views).filter(|v| mask >> v & 1 == 1).collect();
                let all: Vec<usize> = base.iter().chain(&extra).copied().collect();
                if ok(&all) {
                    best = best.min(extra.iter().filter(|v| !base.contains(v)).count());
                }
            }
            assert_eq!(s.cover.len(), best, "{counts:?} {s:?}");
            assert!(ok(&s.views));
            // Every part with pixels somewhere gets exactly one selected view.
            for (p, a) in s.parts.iter().enumerate() {
                let visible = counts[p].iter().any(|&c| c > 0);
                assert_eq!(a.view.is_some(), visible);
                if let Some(v) = a.view {
                    assert!(s.views.contains(&v));
                    assert_eq!(a.pixels, counts[p][v]);
                }
            }
        }
    }

    #[test]
    fn candidates_ring_the_sphere_and_see_it_whole() {
        let grid = ViewGrid::default();
        let views = grid.candidates(Vec3::new(0.1, 0.0, 0.0), 0.8).unwrap();
        assert_eq!(views.len(), 16);
        let front = &views[grid.front_index()];
        assert_eq!((front.elevation_deg, front.azimuth_deg), (45.0, 0.0));
        assert!(front.camera.eye.z > 0.0 && front.camera.eye.x.abs() < 0.1 + 1e-5);
        assert!(views[9].camera.eye.x > 0.1, "azimuth grows towards +X");
        for v in &views {
            // The sphere's silhouette stays inside the image.
            let c = v.camera;
            let d = c.eye.distance(c.target);
            let angular_radius = (0.8 / d).asin().to_degrees();
            assert!(angular_radius <= grid.fov_deg / 2.0 + 1e-3);
            let elevation = ((c.eye.y - c.target.y) / d).asin().to_degrees();
            assert!((elevation - v.elevation_deg).abs() < 1e-3);
        }
        let bad = ViewGrid {
            azimuths: 0,
            ..ViewGrid::default()
        };
        assert!(
            bad.candidates(Vec3::ZERO, 1.0)
                .unwrap_err()
                .to_string()
                .contains("`azimuths`")
        );
    }
}
