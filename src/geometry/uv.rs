//! UV unwrapping in the manner of Blender's "Smart UV Project" (the paper
//! unwraps every material part with it, section 3.4), and texel-density
//! statistics.
//!
//! Faces are clustered by normal: projection directions are picked greedily, the
//! direction least like the ones so far, until every face is within the angle
//! limit of one, and each direction is refined to the mean normal of the faces
//! near it. Every face goes to its closest direction and is projected
//! orthographically on that direction's plane. Within a direction, faces are
//! split into islands by edge connectivity; an island never takes a face whose
//! projection would overlap one it already has (the projection of a connected
//! region can fold over itself), so islands are overlap-free by construction.
//! Islands are turned to their minimum-area bounding rectangle and shelf-packed
//! into the unit square with a margin, all at one scale, so texel density is
//! uniform up to the foreshortening of the projection (at most `1/cos(limit)` in
//! area).

use std::collections::HashMap;

use glam::{Vec2, Vec3};
use serde::{Deserialize, Serialize};

use super::mesh::Mesh;

/// Blender's default angle limit for Smart UV Project, in degrees.
pub const DEFAULT_ANGLE_LIMIT_DEG: f32 = 66.0;

/// Default gap between islands, as a fraction of the UV square (about 2.5
/// texels at 512, so bilinear and mip lookups do not bleed across islands).
pub const DEFAULT_ISLAND_MARGIN: f32 = 0.005;

/// Smart UV Project settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SmartUvOptions {
    /// Faces whose normals differ by more than this (degrees) never share a projection.
    pub angle_limit_deg: f32,
    /// Gap between islands in the unit UV square (half of it at the borders).
    pub margin: f32,
}

impl Default for SmartUvOptions {
    fn default() -> Self {
        SmartUvOptions {
            angle_limit_deg: DEFAULT_ANGLE_LIMIT_DEG,
            margin: DEFAULT_ISLAND_MARGIN,
        }
    }
}

/// The result of unwrapping a set of triangles.
#[derive(Debug, Clone, PartialEq)]
pub struct UvUnwrap {
    /// Per input triangle, the UVs of its corners, inside `[0, 1]^2`.
    pub corner_uvs: Vec<[Vec2; 3]>,
    /// Per input triangle, its island.
    pub islands: Vec<u32>,
    pub island_count: usize,
    /// The margin actually used: smaller than asked when that many islands
    /// could not otherwise fit.
    pub margin: f32,
}

/// Unwraps `triangles` (indices into `positions`, shared vertices welded).
pub fn smart_uv_project(
    positions: &[Vec3],
    triangles: &[[u32; 3]],
    options: &SmartUvOptions,
) -> UvUnwrap {
    let corners: Vec<[Vec3; 3]> = triangles
        .iter()
        .map(|t| t.map(|i| positions[i as usize]))
        .collect();
    let normals: Vec<Vec3> = corners
        .iter()
        .map(|[a, b, c]| (*b - *a).cross(*c - *a).normalize_or_zero())
        .collect();
    let areas: Vec<f32> = corners
        .iter()
        .map(|[a, b, c]| 0.5 * (*b - *a).cross(*c - *a).length())
        .collect();
    let directions = projection_directions(&normals, &areas, options.angle_limit_deg);
    let group: Vec<usize> = normals
        .iter()
        .map(|n| {
            let mut best = 0;
            for (d, dir) in directions.iter().enumerate() {
                if n.dot(*dir) > n.dot(directions[best]) {
                    best = d;
                }
            }
            best
        })
        .collect();

    let adjacency = edge_adjacency(triangles);
    let mut islands = vec![u32::MAX; triangles.len()];
    let mut island_list: Vec<Island> = Vec::new();
    let mut projected = vec![[Vec2::ZERO; 3]; triangles.len()];
    for (t, tri) in corners.iter().enumerate() {
        let (u, v) = plane_basis(directions[group[t]]);
        projected[t] = tri.map(|p| Vec2::new(p.dot(u), p.dot(v)));
    }
    // Grid cells of about twice the mean triangle size.
    let mean_size = projected
        .iter()
        .map(|t| (bbox(t).1 - bbox(t).0).max_element())
        .sum::<f32>()
        / projected.len().max(1) as f32;
    for seed in 0..triangles.len() {
        if islands[seed] != u32::MAX {
            continue;
        }
        let id = island_list.len() as u32;
        let members = grow_island(
            seed,
            id,
            2.0 * mean_size,
            &group,
            &adjacency,
            &projected,
            &mut islands,
        );
        island_list.push(Island::new(members, &projected));
    }

    let (scale, margin, offsets) = pack(&island_list, options.margin);
    let mut corner_uvs = vec![[Vec2::ZERO; 3]; triangles.len()];
    for (island, offset) in island_list.iter().zip(&offsets) {
        for &t in &island.triangles {
            corner_uvs[t] = projected[t].map(|p| *offset + island.to_local(p) * scale);
        }
    }
    UvUnwrap {
        corner_uvs,
        islands,
        island_count: island_list.len(),
        margin,
    }
}

/// Greedy projection directions: see the module docs.
fn projection_directions(normals: &[Vec3], areas: &[f32], angle_limit_deg: f32) -> Vec<Vec3> {
    let limit_cos = angle_limit_deg.to_radians().cos();
    let half_limit_cos = (angle_limit_deg * 0.5).to_radians().cos();
    // Largest faces first, so the first direction is that of the largest face.
    let mut order: Vec<usize> = (0..normals.len()).collect();
    order.sort_by(|&a, &b| areas[b].total_cmp(&areas[a]).then(a.cmp(&b)));
    let mut taken = vec![false; normals.len()];
    let mut directions: Vec<Vec3> = Vec::new();
    let Some(&first) = order.first() else {
        return vec![Vec3::Y];
    };
    let mut seed = normals[first];
    let mut cluster = Vec::new();
    loop {
        for &f in &order {
            if !taken[f] && normals[f].dot(seed) > half_limit_cos {
                taken[f] = true;
                cluster.push(f);
            }
        }
        let mean: Vec3 = cluster.iter().map(|&f| normals[f]).sum();
        if let Some(mean) = mean.try_normalize() {
            directions.push(mean);
        }
        cluster.clear();
        // The free face least like every direction so far.
        let mut most_unlike = None;
        let mut most_unlike_cos = 1.0f32;
        for &f in &order {
            if taken[f] || normals[f] == Vec3::ZERO {
                continue;
            }
            let closest = directions
                .iter()
                .map(|d| d.dot(normals[f]))
                .fold(-1.0f32, f32::max);
            if closest < most_unlike_cos {
                most_unlike_cos = closest;
                most_unlike = Some(f);
            }
        }
        match most_unlike {
            Some(f) if most_unlike_cos < limit_cos => {
                seed = normals[f];
                taken[f] = true;
                cluster.push(f);
            }
            _ if !directions.is_empty() => break,
            _ => return vec![Vec3::Y],
        }
    }
    directions
}

/// An orthonormal basis `(u, v)` of the plane seen from `direction`, oriented so
/// a texture is upright and not mirrored when the faces are seen from the front.
fn plane_basis(direction: Vec3) -> (Vec3, Vec3) {
    let up = if direction.y.abs() < 0.999 {
        Vec3::Y
    } else {
        Vec3::NEG_Z
    };
    let u = up.cross(direction).normalize();
    (u, direction.cross(u))
}

/// For each triangle, the triangles sharing one of its edges.
fn edge_adjacency(triangles: &[[u32; 3]]) -> Vec<Vec<usize>> {
    let mut by_edge: HashMap<(u32, u32), Vec<usize>> = HashMap::new();
    for (t, tri) in triangles.iter().enumerate() {
        for k in 0..3 {
            let (a, b) = (tri[k], tri[(k + 1) % 3]);
            by_edge.entry((a.min(b), a.max(b))).or_default().push(t);
        }
    }
    let mut adjacency = vec![Vec::new(); triangles.len()];
    for faces in by_edge.values() {
        for &a in faces {
            for &b in faces {
                if a != b {
                    adjacency[a].push(b);
                }
            }
        }
    }
    for list in &mut adjacency {
        list.sort_unstable();
        list.dedup();
    }
    adjacency
}

/// Breadth-first growth of one island from `seed` over edge neighbours in the
/// same projection group, refusing faces that would overlap the island.
fn grow_island(
    seed: usize,
    id: u32,
    cell: f32,
    group: &[usize],
    adjacency: &[Vec<usize>],
    projected: &[[Vec2; 3]],
    islands: &mut [u32],
) -> Vec<usize> {
    let mut guard = OverlapGuard::new(cell);
    let mut members = vec![seed];
    islands[seed] = id;
    guard.insert(seed, &projected[seed]);
    let mut next = 0;
    while next < members.len() {
        let t = members[next];
        next += 1;
        for &n in &adjacency[t] {
            if islands[n] != u32::MAX || group[n] != group[seed] {
                continue;
            }
            if guard.overlaps(&projected[n], projected) {
                continue;
            }
            islands[n] = id;
            guard.insert(n, &projected[n]);
            members.push(n);
        }
    }
    members
}

/// A uniform grid of an island's projected triangles, to find overlaps fast.
/// Triangles much larger than a cell are kept aside and always tested.
struct OverlapGuard {
    cell: f32,
    grid: HashMap<(i32, i32), Vec<usize>>,
    large: Vec<usize>,
    all: Vec<usize>,
}

/// Triangles spanning more cells than this per axis go to the `large` list.
const MAX_CELL_SPAN: i32 = 8;

impl OverlapGuard {
    fn new(cell: f32) -> Self {
        OverlapGuard {
            cell: if cell > 0.0 && cell.is_finite() {
                cell
            } else {
                1.0
            },
            grid: HashMap::new(),
            large: Vec::new(),
            all: Vec::new(),
        }
    }

    /// The cell range of a triangle, or `None` if it is too large for the grid.
    fn cells(&self, tri: &[Vec2; 3]) -> Option<(glam::IVec2, glam::IVec2)> {
        let (lo, hi) = bbox(tri);
        let lo = (lo / self.cell).floor().as_ivec2();
        let hi = (hi / self.cell).floor().as_ivec2();
        ((hi - lo).max_element() <= MAX_CELL_SPAN).then_some((lo, hi))
    }

    fn insert(&mut self, t: usize, tri: &[Vec2; 3]) {
        self.all.push(t);
        match self.cells(tri) {
            Some((lo, hi)) => {
                for y in lo.y..=hi.y {
                    for x in lo.x..=hi.x {
                        self.grid.entry((x, y)).or_default().push(t);
                    }
                }
            }
            None => self.large.push(t),
        }
    }

    fn overlaps(&self, tri: &[Vec2; 3], projected: &[[Vec2; 3]]) -> bool {
        let hit = |list: &[usize]| list.iter().any(|&o| triangles_overlap(tri, &projected[o]));
        match self.cells(tri) {
            Some((lo, hi)) => {
                hit(&self.large)
                    || (lo.y..=hi.y).any(|y| {
                        (lo.x..=hi.x).any(|x| self.grid.get(&(x, y)).is_some_and(|l| hit(l)))
                    })
            }
            None => hit(&self.all),
        }
    }
}

fn bbox(tri: &[Vec2; 3]) -> (Vec2, Vec2) {
    (
        tri[0].min(tri[1]).min(tri[2]),
        tri[0].max(tri[1]).max(tri[2]),
    )
}

/// Whether the interiors of two triangles overlap by more than a rounding
/// error (touching along an edge or at a vertex is not overlapping). Separating
/// axis test: two convex polygons with disjoint interiors are separated by a
/// line parallel to one of their edges.
pub fn triangles_overlap(a: &[Vec2; 3], b: &[Vec2; 3]) -> bool {
    let scale = (bbox(a).1 - bbox(a).0)
        .max_element()
        .max((bbox(b).1 - bbox(b).0).max_element());
    // Relative to the triangles' size, and never below the rounding of their
    // coordinates (tiny triangles far from the origin).
    let magnitude = a
        .iter()
        .chain(b)
        .map(|p| p.abs().max_element())
        .fold(0.0f32, f32::max);
    let tolerance = (1e-5 * scale).max(8.0 * f32::EPSILON * magnitude);
    for tri in [a, b] {
        for k in 0..3 {
            let edge = tri[(k + 1) % 3] - tri[k];
            let Some(axis) = edge.perp().try_normalize() else {
                continue;
            };
            let (a_lo, a_hi) = project(a, axis);
            let (b_lo, b_hi) = project(b, axis);
            if a_hi.min(b_hi) - a_lo.max(b_lo) <= tolerance {
                return false;
            }
        }
    }
    // A degenerate triangle has no interior.
    let area = |t: &[Vec2; 3]| (t[1] - t[0]).perp_dot(t[2] - t[0]).abs();
    area(a) > 0.0 && area(b) > 0.0
}

fn project(tri: &[Vec2; 3], axis: Vec2) -> (f32, f32) {
    let d = tri.map(|p| p.dot(axis));
    (d[0].min(d[1]).min(d[2]), d[0].max(d[1]).max(d[2]))
}

/// An island: its triangles and the rigid map from its projection plane to a
/// box with its minimum corner at the origin.
struct Island {
    triangles: Vec<usize>,
    /// Rotation (cos, sin) applied to projected points.
    rotation: Vec2,
    /// Subtracted after the rotation.
    origin: Vec2,
    size: Vec2,
}

impl Island {
    fn new(triangles: Vec<usize>, projected: &[[Vec2; 3]]) -> Self {
        let points: Vec<Vec2> = triangles.iter().flat_map(|&t| projected[t]).collect();
        let hull = convex_hull(&points);
        // The minimum-area bounding rectangle has a side along a hull edge.
        let mut best = (f32::INFINITY, Vec2::X);
        for k in 0..hull.len() {
            let Some(edge) = (hull[(k + 1) % hull.len()] - hull[k]).try_normalize() else {
                continue;
            };
            // Rotating by the inverse of the edge direction lays the edge along +x.
            let rotation = Vec2::new(edge.x, -edge.y);
            let (lo, hi) = extent(&hull, rotation);
            let area = (hi - lo).x * (hi - lo).y;
            if area < best.0 {
                best = (area, rotation);
            }
        }
        let mut rotation = best.1;
        let (lo, hi) = extent(&hull, rotation);
        // Landscape boxes shelf-pack better.
        if (hi - lo).y > (hi - lo).x {
            rotation = rotation.rotate(Vec2::new(0.0, 1.0));
        }
        let (lo, hi) = if hull.is_empty() {
            (Vec2::ZERO, Vec2::ZERO)
        } else {
            extent(&hull, rotation)
        };
        Island {
            triangles,
            rotation,
            origin: lo,
            size: hi - lo,
        }
    }

    fn to_local(&self, p: Vec2) -> Vec2 {
        self.rotation.rotate(p) - self.origin
    }
}

fn extent(points: &[Vec2], rotation: Vec2) -> (Vec2, Vec2) {
    points
        .iter()
        .fold((Vec2::INFINITY, Vec2::NEG_INFINITY), |(lo, hi), p| {
            let q = rotation.rotate(*p);
            (lo.min(q), hi.max(q))
        })
}

/// Andrew's monotone chain; counter-clockwise, without collinear points.
fn convex_hull(points: &[Vec2]) -> Vec<Vec2> {
    let mut sorted: Vec<Vec2> = points.to_vec();
    sorted.sort_by(|a, b| a.x.total_cmp(&b.x).then(a.y.total_cmp(&b.y)));
    sorted.dedup();
    if sorted.len() < 3 {
        return sorted;
    }
    let cross = |o: Vec2, a: Vec2, b: Vec2| (a - o).perp_dot(b - o);
    let mut hull: Vec<Vec2> = Vec::with_capacity(sorted.len() * 2);
    for pass in 0..2 {
        let start = hull.len();
        let iter: Box<dyn Iterator<Item = &Vec2>> = if pass == 0 {
            Box::new(sorted.iter())
        } else {
            Box::new(sorted.iter().rev())
        };
        for &p in iter {
            while hull.len() >= start + 2
                && cross(hull[hull.len() - 2], hull[hull.len() - 1], p) <= 0.0
            {
                hull.pop();
            }
            hull.push(p);
        }
        hull.pop();
    }
    hull
}

/// Shelf-packs the islands' boxes into the unit square: returns the common scale,
/// the margin used, and each island's offset. The scale is the largest that
/// fits, found by bisection.
fn pack(islands: &[Island], margin: f32) -> (f32, f32, Vec<Vec2>) {
    let mut order: Vec<usize> = (0..islands.len()).collect();
    order.sort_by(|&a, &b| {
        islands[b]
            .size
            .y
            .total_cmp(&islands[a].size.y)
            .then(islands[b].size.x.total_cmp(&islands[a].size.x))
            .then(a.cmp(&b))
    });
    let mut margin = margin.max(0.0);
    // So many islands that even points with margins do not fit: shrink the margin.
    while margin > 0.0 && shelf_pack(islands, &order, 0.0, margin).is_none() {
        margin *= 0.5;
        if margin < 1e-7 {
            margin = 0.0;
        }
    }
    let largest = islands
        .iter()
        .map(|i| i.size.max_element())
        .fold(0.0f32, f32::max);
    if largest <= 0.0 {
        let offsets = shelf_pack(islands, &order, 0.0, margin)
            .unwrap_or_else(|| vec![Vec2::ZERO; islands.len()]);
        return (0.0, margin, offsets);
    }
    let (mut lo, mut hi) = (0.0f32, 1.0 / largest);
    if shelf_pack(islands, &order, hi, margin).is_some() {
        lo = hi;
    } else {
        for _ in 0..40 {
            let mid = 0.5 * (lo + hi);
            if shelf_pack(islands, &order, mid, margin).is_some() {
                lo = mid;
            } else {
                hi = mid;
            }
        }
    }
    let offsets =
        shelf_pack(islands, &order, lo, margin).unwrap_or_else(|| vec![Vec2::ZERO; islands.len()]);
    (lo, margin, offsets)
}

/// Places each island's box, padded by half the margin on every side, left to
/// right in shelves of decreasing height; `None` if they do not fit.
fn shelf_pack(islands: &[Island], order: &[usize], scale: f32, margin: f32) -> Option<Vec<Vec2>> {
    let mut offsets = vec![Vec2::ZERO; islands.len()];
    let (mut x, mut y, mut shelf) = (0.0f32, 0.0f32, 0.0f32);
    for &i in order {
        let size = islands[i].size * scale + Vec2::splat(margin);
        if size.x > 1.0 {
            return None;
        }
        if x + size.x > 1.0 {
            y += shelf;
            x = 0.0;
            shelf = 0.0;
        }
        if y + size.y > 1.0 {
            return None;
        }
        offsets[i] = Vec2::new(x, y) + Vec2::splat(margin * 0.5);
        x += size.x;
        shelf = shelf.max(size.y);
    }
    Some(offsets)
}

/// How uniform a part's texel density is: per triangle, the linear density
/// `sqrt(uv area / surface area)`, and its area-weighted quantiles.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct DensityStats {
    pub p05: f64,
    pub median: f64,
    pub p95: f64,
    /// `p95 / p05`: 1 is perfectly uniform.
    pub spread: f64,
}

/// Texel-density statistics of one part, `None` if it has no area or no UV area.
pub fn texel_density(mesh: &Mesh, part: u32) -> Option<DensityStats> {
    let mut samples: Vec<(f64, f64)> = Vec::new();
    for (t, tri) in mesh.triangles.iter().enumerate() {
        if mesh.triangle_parts[t] != part {
            continue;
        }
        let area = f64::from(mesh.triangle_area(t));
        let [a, b, c] = tri.map(|i| mesh.uvs[i as usize]);
        let uv_area = 0.5 * f64::from((b - a).perp_dot(c - a).abs());
        if area > 0.0 {
            samples.push(((uv_area / area).sqrt(), area));
        }
    }
    samples.sort_by(|a, b| a.0.total_cmp(&b.0));
    let total: f64 = samples.iter().map(|s| s.1).sum();
    if total <= 0.0 {
        return None;
    }
    let quantile = |q: f64| {
        let mut acc = 0.0;
        for &(d, w) in &samples {
            acc += w;
            if acc >= q * total {
                return d;
            }
        }
        samples.last().map_or(0.0, |s| s.0)
    };
    let (p05, median, p95) = (quantile(0.05), quantile(0.5), quantile(0.95));
    if p95 <= 0.0 {
        return None;
    }
    Some(DensityStats {
        p05,
        median,
        p95,
        spread: if p05 > 0.0 { p95 / p05 } else { f64::INFINITY },
    })
}

/// The first pair of triangles whose UV interiors overlap, by brute force over
/// a grid (for tests and checks; `O(n)` for well-spread UVs).
pub fn find_uv_overlap(corner_uvs: &[[Vec2; 3]]) -> Option<(usize, usize)> {
    let cell = 1.0 / 256.0;
    let mut grid: HashMap<(i32, i32), Vec<usize>> = HashMap::new();
    for (t, tri) in corner_uvs.iter().enumerate() {
        let (lo, hi) = bbox(tri);
        let (lo, hi) = (
            (lo / cell).floor().as_ivec2(),
            (hi / cell).floor().as_ivec2(),
        );
        for y in lo.y..=hi.y {
            for x in lo.x..=hi.x {
                let list = grid.entry((x, y)).or_default();
                if let Some(&o) = list
                    .iter()
                    .find(|&&o| triangles_overlap(tri, &corner_uvs[o]))
                {
                    return Some((o, t));
                }
                list.push(t);
            }
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::util::Rng;

    /// A UV sphere of radius 0.5 (welded, poles shared).
    fn sphere(rings: u32, segments: u32) -> (Vec<Vec3>, Vec<[u32; 3]>) {
        let mut positions = vec![Vec3::new(0.0, 0.5, 0.0)];
        for r in 1..rings {
            let theta = std::f32::consts::PI * r as f32 / rings as f32;
            for s in 0..segments {
                let phi = std::f32::consts::TAU * s as f32 / segments as f32;
                positions.push(
                    0.5 * Vec3::new(
                        theta.sin() * phi.cos(),
                        theta.cos(),
                        theta.sin() * phi.sin(),
                    ),
                );
            }
        }
        positions.push(Vec3::new(0.0, -0.5, 0.0));
        let ring = |r: u32, s: u32| 1 + (r - 1) * segments + s % segments;
        let bottom = positions.len() as u32 - 1;
        let mut triangles = Vec::new();
        for s in 0..segments {
            triangles.push([0, ring(1, s + 1), ring(1, s)]);
            triangles.push([bottom, ring(rings - 1, s), ring(rings - 1, s + 1)]);
            for r in 1..rings - 1 {
                triangles.push([ring(r, s), ring(r, s + 1), ring(r + 1, s + 1)]);
                triangles.push([ring(r, s), ring(r + 1, s + 1), ring(r + 1, s)]);
            }
        }
        (positions, triangles)
    }

    fn check_unwrap(positions: &[Vec3], triangles: &[[u32; 3]], unwrap: &UvUnwrap, margin: f32) {
        // Inside the unit square.
        for uv in unwrap.corner_uvs.iter().flatten() {
            assert!(
                uv.cmpge(Vec2::ZERO).all() && uv.cmple(Vec2::ONE).all(),
                "{uv}"
            );
        }
        // No two triangles overlap, whether in one island or in two.
        assert_eq!(find_uv_overlap(&unwrap.corner_uvs), None);
        // Islands keep at least the margin between their boxes.
        let mut boxes = vec![(Vec2::INFINITY, Vec2::NEG_INFINITY); unwrap.island_count];
        for (t, uvs) in unwrap.corner_uvs.iter().enumerate() {
            let b = &mut boxes[unwrap.islands[t] as usize];
            for uv in uvs {
                b.0 = b.0.min(*uv);
                b.1 = b.1.max(*uv);
            }
        }
        for (i, a) in boxes.iter().enumerate() {
            for b in &boxes[i + 1..] {
                let gap = (b.0 - a.1).max(a.0 - b.1).max_element();
                assert!(
                    gap >= margin * 0.999,
                    "islands {a:?} and {b:?} are {gap} apart"
                );
            }
        }
        // Every corner of one island is one rigid image of the surface:
        // edge lengths are foreshortened but never stretched.
        let scale = unwrap_scale(positions, triangles, unwrap);
        for (t, tri) in triangles.iter().enumerate() {
            let p = tri.map(|i| positions[i as usize]);
            let uv = unwrap.corner_uvs[t];
            for k in 0..3 {
                let world = p[k].distance(p[(k + 1) % 3]);
                let tex = uv[k].distance(uv[(k + 1) % 3]);
                assert!(
                    tex <= world * scale * 1.0001 + 1e-6,
                    "edge stretched: {tex} vs {}",
                    world * scale
                );
            }
        }
    }

    /// The packing scale: the largest UV / world edge-length ratio.
    fn unwrap_scale(positions: &[Vec3], triangles: &[[u32; 3]], unwrap: &UvUnwrap) -> f32 {
        let mut scale = 0.0f32;
        for (t, tri) in triangles.iter().enumerate() {
            let p = tri.map(|i| positions[i as usize]);
            let uv = unwrap.corner_uvs[t];
            for k in 0..3 {
                scale = scale.max(uv[k].distance(uv[(k + 1) % 3]) / p[k].distance(p[(k + 1) % 3]));
            }
        }
        scale
    }

    #[test]
    fn a_cube_unwraps_into_six_undistorted_islands() {
        let mut mesh = crate::geometry::mesh::test_meshes::cube(0.5);
        let (positions, index) = crate::geometry::load::weld(&mesh.positions, 1e-6);
        let triangles: Vec<[u32; 3]> = mesh
            .triangles
            .iter()
            .map(|t| t.map(|i| index[i as usize]))
            .collect();
        let unwrap = smart_uv_project(&positions, &triangles, &SmartUvOptions::default());
        assert_eq!(unwrap.island_count, 6);
        check_unwrap(&positions, &triangles, &unwrap, DEFAULT_ISLAND_MARGIN);
        // Axis-aligned faces are projected without foreshortening: uniform density.
        for (t, uv) in unwrap.corner_uvs.iter().enumerate() {
            let c = mesh.triangles[t];
            for k in 0..3 {
                mesh.uvs[c[k] as usize] = uv[k];
            }
        }
        let stats = texel_density(&mesh, 0).unwrap();
        assert!((stats.spread - 1.0).abs() < 1e-4, "{stats:?}");
    }

    #[test]
    fn a_sphere_has_bounded_foreshortening_and_no_overlaps() {
        let (positions, triangles) = sphere(16, 24);
        let options = SmartUvOptions::default();
        let unwrap = smart_uv_project(&positions, &triangles, &options);
        check_unwrap(&positions, &triangles, &unwrap, options.margin);
        // Linear density within sqrt(1 / cos(limit)) across the whole part.
        let scale = unwrap_scale(&positions, &triangles, &unwrap);
        for (t, tri) in triangles.iter().enumerate() {
            let p = tri.map(|i| positions[i as usize]);
            let world = 0.5 * (p[1] - p[0]).cross(p[2] - p[0]).length();
            let uv = unwrap.corner_uvs[t];
            let tex = 0.5 * (uv[1] - uv[0]).perp_dot(uv[2] - uv[0]).abs();
            let ratio = tex / (world * scale * scale);
            // The clustered directions are means, so a face may sit a little
            // beyond the limit of the final direction.
            let bound = (options.angle_limit_deg + 10.0).to_radians().cos();
            assert!(ratio > bound && ratio <= 1.0001, "area ratio {ratio}");
        }
        // A sphere is connected: far fewer islands than faces.
        assert!(unwrap.island_count < 20, "{} islands", unwrap.island_count);
    }

    #[test]
    fn folded_projection_is_split_not_overlapped() {
        // A helical ramp: every face looks up (one projection group, connected),
        // but one and a half turns project onto themselves.
        let mut positions = Vec::new();
        let mut triangles = Vec::new();
        let steps = 60;
        for i in 0..=steps {
            let a = 3.0 * std::f32::consts::PI * i as f32 / steps as f32;
            let h = 0.02 * i as f32 / steps as f32;
            positions.push(Vec3::new(0.2 * a.cos(), h, 0.2 * a.sin()));
            positions.push(Vec3::new(0.5 * a.cos(), h, 0.5 * a.sin()));
        }
        for i in 0..steps as u32 {
            let (a, b, c, d) = (2 * i, 2 * i + 1, 2 * i + 2, 2 * i + 3);
            triangles.push([a, c, b]);
            triangles.push([b, c, d]);
        }
        let unwrap = smart_uv_project(&positions, &triangles, &SmartUvOptions::default());
        assert!(unwrap.island_count >= 2);
        check_unwrap(&positions, &triangles, &unwrap, DEFAULT_ISLAND_MARGIN);
    }

    #[test]
    fn a_random_soup_packs_many_islands_without_overlap() {
        let mut rng = Rng::new(11);
        let mut positions = Vec::new();
        let mut triangles = Vec::new();
        for t in 0..400u32 {
            let c = Vec3::new(
                rng.range_f32(-0.5, 0.5),
                rng.range_f32(-0.5, 0.5),
                rng.range_f32(-0.5, 0.5),
            );
            for _ in 0..3 {
                positions.push(
                    c + 0.05
                        * Vec3::new(
                            rng.range_f32(-1.0, 1.0),
                            rng.range_f32(-1.0, 1.0),
                            rng.range_f32(-1.0, 1.0),
                        ),
                );
            }
            triangles.push([3 * t, 3 * t + 1, 3 * t + 2]);
        }
        let unwrap = smart_uv_project(&positions, &triangles, &SmartUvOptions::default());
        assert_eq!(unwrap.island_count, 400);
        check_unwrap(&positions, &triangles, &unwrap, DEFAULT_ISLAND_MARGIN);
        // The packing is not wasteful: the islands cover a fair share of the square.
        let used: f32 = unwrap
            .corner_uvs
            .iter()
            .map(|uv| 0.5 * (uv[1] - uv[0]).perp_dot(uv[2] - uv[0]).abs())
            .sum();
        assert!(used > 0.15, "islands cover only {used} of the UV square");
    }

    /// The area of the intersection of two triangles, by clipping one with the
    /// other's half-planes (Sutherland-Hodgman).
    fn intersection_area(a: &[Vec2; 3], b: &[Vec2; 3]) -> f32 {
        let orient = (b[1] - b[0]).perp_dot(b[2] - b[0]).signum();
        let mut poly: Vec<Vec2> = a.to_vec();
        for k in 0..3 {
            let (p, q) = (b[k], b[(k + 1) % 3]);
            let side = |x: Vec2| orient * (q - p).perp_dot(x - p);
            let mut out = Vec::new();
            for i in 0..poly.len() {
                let (s, e) = (poly[i], poly[(i + 1) % poly.len()]);
                let (ds, de) = (side(s), side(e));
                if ds >= 0.0 {
                    out.push(s);
                }
                if (ds >= 0.0) != (de >= 0.0) {
                    out.push(s + (e - s) * (ds / (ds - de)));
                }
            }
            poly = out;
            if poly.is_empty() {
                return 0.0;
            }
        }
        let n = poly.len();
        (0..n)
            .map(|i| poly[i].perp_dot(poly[(i + 1) % n]))
            .sum::<f32>()
            .abs()
            * 0.5
    }

    #[test]
    fn overlap_test_matches_clipping() {
        let mut rng = Rng::new(5);
        let (mut overlapping, mut disjoint) = (0, 0);
        for _ in 0..2000 {
            let mut tri = || [(); 3].map(|_| Vec2::new(rng.next_f32(), rng.next_f32()));
            let (a, b) = (tri(), tri());
            let area = intersection_area(&a, &b);
            if area > 1e-4 {
                overlapping += 1;
                assert!(
                    triangles_overlap(&a, &b),
                    "missed overlap of area {area}: {a:?} {b:?}"
                );
            } else if area == 0.0 {
                disjoint += 1;
                assert!(!triangles_overlap(&a, &b), "false overlap: {a:?} {b:?}");
            }
        }
        assert!(
            overlapping > 200 && disjoint > 200,
            "{overlapping} {disjoint}"
        );
        // Touching along an edge is not overlapping.
        let a = [Vec2::ZERO, Vec2::X, Vec2::Y];
        let b = [Vec2::X, Vec2::ONE, Vec2::Y];
        assert!(!triangles_overlap(&a, &b));
    }
}
