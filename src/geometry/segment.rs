//! Automatic material parts for a mesh that loads as one part (`parts =
//! "auto"`; the paper leaves segmentation to future work). Geometry only:
//! connected components; congruent components (same area and box, e.g. four
//! legs) become one part; components under [`TINY_AREA`] of the total join
//! the part nearest to them. Parts are named by role where it can be guessed
//! (`body`: the largest; `top`: a flat part above the rest; `legs`: three or
//! more congruent pieces reaching the floor) and numbered otherwise.
//! Splitting one connected component (by texture colour or curvature) is not
//! done.

use glam::Vec3;

use super::mesh::Bounds;

/// Components smaller than this fraction of the total area join a neighbour.
pub const TINY_AREA: f32 = 0.01;

/// Relative tolerance for two components to count as copies of one piece.
const CONGRUENT: f32 = 0.03;

/// Per-triangle part labels and the parts' names.
#[derive(Debug, Clone, PartialEq)]
pub struct Segmentation {
    pub labels: Vec<u32>,
    pub names: Vec<String>,
}

fn find(parent: &mut [u32], mut x: u32) -> u32 {
    while parent[x as usize] != x {
        parent[x as usize] = parent[parent[x as usize] as usize];
        x = parent[x as usize];
    }
    x
}

/// One connected piece: its triangles, area and bounds.
struct Piece {
    triangles: Vec<usize>,
    area: f32,
    bounds: Bounds,
}

/// Segments welded triangles (`positions` indexed by `triangles`).
pub fn segment(positions: &[Vec3], triangles: &[[u32; 3]]) -> Segmentation {
    let mut parent: Vec<u32> = (0..positions.len() as u32).collect();
    for tri in triangles {
        let a = find(&mut parent, tri[0]);
        for &v in &tri[1..] {
            let b = find(&mut parent, v);
            if a != b {
                parent[b as usize] = a;
            }
        }
    }
    let mut index_of_root = std::collections::HashMap::new();
    let mut pieces: Vec<Piece> = Vec::new();
    for (t, tri) in triangles.iter().enumerate() {
        let root = find(&mut parent, tri[0]);
        let k = *index_of_root.entry(root).or_insert_with(|| {
            pieces.push(Piece {
                triangles: Vec::new(),
                area: 0.0,
                bounds: Bounds {
                    min: Vec3::splat(f32::INFINITY),
                    max: Vec3::splat(f32::NEG_INFINITY),
                },
            });
            pieces.len() - 1
        });
        let [a, b, c] = tri.map(|i| positions[i as usize]);
        let piece = &mut pieces[k];
        piece.triangles.push(t);
        piece.area += 0.5 * (b - a).cross(c - a).length();
        for p in [a, b, c] {
            piece.bounds.min = piece.bounds.min.min(p);
            piece.bounds.max = piece.bounds.max.max(p);
        }
    }
    let total: f32 = pieces
        .iter()
        .map(|p| p.area)
        .sum::<f32>()
        .max(f32::MIN_POSITIVE);

    // Groups: congruent big pieces together; tiny ones wait.
    let mut group_of = vec![usize::MAX; pieces.len()];
    let mut groups: Vec<Vec<usize>> = Vec::new();
    let mut order: Vec<usize> = (0..pieces.len()).collect();
    order.sort_by(|&a, &b| pieces[b].area.total_cmp(&pieces[a].area));
    let close = |x: f32, y: f32| (x - y).abs() <= CONGRUENT * x.abs().max(y.abs()).max(1e-9);
    let extents = |p: &Piece| {
        let mut e = p.bounds.extent().to_array();
        e.sort_by(f32::total_cmp);
        e
    };
    for &k in &order {
        if pieces[k].area < TINY_AREA * total {
            continue;
        }
        let found = groups.iter().position(|g| {
            let first = &pieces[g[0]];
            close(first.area, pieces[k].area)
                && extents(first)
                    .iter()
                    .zip(extents(&pieces[k]))
                    .all(|(&x, y)| close(x, y))
        });
        match found {
            Some(g) => {
                groups[g].push(k);
                group_of[k] = g;
            }
            None => {
                group_of[k] = groups.len();
                groups.push(vec![k]);
            }
        }
    }
    if groups.is_empty() {
        // Nothing but tiny pieces: the largest stands for the rest.
        group_of[order[0]] = 0;
        groups.push(vec![order[0]]);
    }
    // Tiny pieces join the group of the nearest grouped piece (box to box).
    let gap = |a: &Bounds, b: &Bounds| (a.min - b.max).max(b.min - a.max).max(Vec3::ZERO).length();
    for &k in &order {
        if group_of[k] != usize::MAX {
            continue;
        }
        let nearest = (0..pieces.len())
            .filter(|&j| group_of[j] != usize::MAX && pieces[j].area >= TINY_AREA * total)
            .min_by(|&a, &b| {
                gap(&pieces[k].bounds, &pieces[a].bounds)
                    .total_cmp(&gap(&pieces[k].bounds, &pieces[b].bounds))
            })
            .unwrap_or(order[0]);
        group_of[k] = group_of[nearest];
        groups[group_of[k]].push(k);
    }

    let mut labels = vec![0u32; triangles.len()];
    for (k, piece) in pieces.iter().enumerate() {
        for &t in &piece.triangles {
            labels[t] = group_of[k] as u32;
        }
    }
    let names = name_groups(&pieces, &groups);
    Segmentation { labels, names }
}

/// Role names for the groups (see the module doc), unique, else `part_N`.
fn name_groups(pieces: &[Piece], groups: &[Vec<usize>]) -> Vec<String> {
    let area = |g: &Vec<usize>| g.iter().map(|&k| pieces[k].area).sum::<f32>();
    let bounds = |g: &Vec<usize>| {
        g.iter().fold(
            Bounds {
                min: Vec3::splat(f32::INFINITY),
                max: Vec3::splat(f32::NEG_INFINITY),
            },
            |b, &k| Bounds {
                min: b.min.min(pieces[k].bounds.min),
                max: b.max.max(pieces[k].bounds.max),
            },
        )
    };
    let all = groups.iter().map(bounds).fold(
        Bounds {
            min: Vec3::splat(f32::INFINITY),
            max: Vec3::splat(f32::NEG_INFINITY),
        },
        |a, b| Bounds {
            min: a.min.min(b.min),
            max: a.max.max(b.max),
        },
    );
    let height = (all.max.y - all.min.y).max(1e-9);
    let largest = (0..groups.len())
        .max_by(|&a, &b| area(&groups[a]).total_cmp(&area(&groups[b])))
        .unwrap_or(0);
    let mut names: Vec<String> = Vec::with_capacity(groups.len());
    let mut used = std::collections::BTreeSet::new();
    for (g, members) in groups.iter().enumerate() {
        let b = bounds(members);
        let e = b.extent();
        let role = if members.len() >= 3
            && (b.min.y - all.min.y) < 0.05 * height
            && members.iter().all(|&k| {
                pieces[k].bounds.extent().y
                    > 2.0 * pieces[k].bounds.extent().x.min(pieces[k].bounds.extent().z)
            }) {
            Some("legs")
        } else if all.max.y - b.max.y < 0.05 * height && e.y < 0.2 * e.x.min(e.z) {
            Some("top")
        } else if g == largest {
            Some("body")
        } else {
            None
        };
        let name = match role {
            Some(r) if used.insert(r.to_string()) => r.to_string(),
            _ => format!("part_{}", g + 1),
        };
        names.push(name);
    }
    names
}

/// Area-weighted mean, over the true parts, of each true part's best face-area
/// IoU with a recovered part: how well `found` recovers `truth` (both per-triangle labels).
pub fn part_iou(areas: &[f32], truth: &[u32], found: &[u32]) -> f32 {
    let mut joint: std::collections::HashMap<(u32, u32), f32> = std::collections::HashMap::new();
    let mut truth_area: std::collections::HashMap<u32, f32> = std::collections::HashMap::new();
    let mut found_area: std::collections::HashMap<u32, f32> = std::collections::HashMap::new();
    for ((&a, &t), &f) in areas.iter().zip(truth).zip(found) {
        *joint.entry((t, f)).or_default() += a;
        *truth_area.entry(t).or_default() += a;
        *found_area.entry(f).or_default() += a;
    }
    let total: f32 = truth_area.values().sum();
    truth_area
        .iter()
        .map(|(&t, &ta)| {
            let best = joint
                .iter()
                .filter(|((jt, _), _)| *jt == t)
                .map(|((_, f), &i)| i / (ta + found_area[f] - i))
                .fold(0.0f32, f32::max);
            best * ta / total
        })
        .sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An axis-aligned box as 12 triangles, appended to `positions`/`triangles`.
    fn cuboid(positions: &mut Vec<Vec3>, triangles: &mut Vec<[u32; 3]>, min: Vec3, max: Vec3) {
        let base = positions.len() as u32;
        for i in 0..8 {
            positions.push(Vec3::new(
                if i & 1 == 0 { min.x } else { max.x },
                if i & 2 == 0 { min.y } else { max.y },
                if i & 4 == 0 { min.z } else { max.z },
            ));
        }
        for [a, b, c, d] in [
            [0, 1, 3, 2],
            [4, 6, 7, 5],
            [0, 4, 5, 1],
            [2, 3, 7, 6],
            [0, 2, 6, 4],
            [1, 5, 7, 3],
        ] {
            triangles.push([base + a, base + b, base + c]);
            triangles.push([base + a, base + c, base + d]);
        }
    }

    #[test]
    fn a_table_splits_into_top_and_legs() {
        let (mut p, mut t) = (Vec::new(), Vec::new());
        cuboid(
            &mut p,
            &mut t,
            Vec3::new(-1.0, 0.9, -0.6),
            Vec3::new(1.0, 1.0, 0.6),
        );
        for (x, z) in [(-0.9, -0.5), (0.8, -0.5), (-0.9, 0.4), (0.8, 0.4)] {
            cuboid(
                &mut p,
                &mut t,
                Vec3::new(x, 0.0, z),
                Vec3::new(x + 0.1, 0.9, z + 0.1),
            );
        }
        // A screw: tiny, it joins its neighbour.
        cuboid(
            &mut p,
            &mut t,
            Vec3::new(0.0, 0.85, 0.0),
            Vec3::new(0.01, 0.9, 0.01),
        );
        let seg = segment(&p, &t);
        assert_eq!(seg.names.len(), 2, "{:?}", seg.names);
        let top = seg.labels[0];
        assert_eq!(seg.names[top as usize], "top");
        let legs = seg.labels[12];
        assert_eq!(seg.names[legs as usize], "legs");
        assert!(seg.labels[12..60].iter().all(|&l| l == legs));
        assert_eq!(seg.labels[60], top, "the screw joins the nearest part");
        let areas = vec![1.0; t.len()];
        let truth: Vec<u32> = (0..t.len())
            .map(|k| u32::from((12..60).contains(&k)))
            .collect();
        let iou = part_iou(&areas, &truth, &seg.labels);
        assert!(iou > 0.95, "{iou}");
        assert!(part_iou(&areas, &truth, &vec![0; t.len()]) < 0.9);
    }
}
