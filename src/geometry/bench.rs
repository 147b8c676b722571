//! `texpro-flow bench raycast`: BVH build time and primary-ray throughput over
//! the part masks of all candidate views, the work `views.select` does most.
//!
//! Two ways of finding the same hits are timed: the screen-space binned
//! primary pass the masks use ([`super::primary`]) and one BVH query per ray
//! ([`super::render::trace_primary_rays`]); their hits are compared.
//!
//! With an export folder it also writes what `benches/peers/raycast_open3d.py`
//! needs to cast the identical rays with Open3D: the normalised mesh
//! (`mesh.bin`, the [`super::meshfile`] format), the rays (`rays.bin`: per ray
//! six little-endian `f32`, origin then unit direction, view by view, rows from
//! the top) and our hit triangle per ray (`hits.bin`: `u32`, `u32::MAX` for a
//! miss), so the peer can check it traced the same thing.

use std::fmt;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use super::bvh::{Bvh, Hit};
use super::error::GeometryError;
use super::load::{LoadOptions, load};
use super::meshfile::write_mesh;
use super::render::{NO_HIT, trace_primary, trace_primary_rays};
use super::views::{CandidateView, DEFAULT_ELEVATIONS_DEG, ViewGrid};

/// What to measure.
#[derive(Debug, Clone, PartialEq)]
pub struct RaycastBenchOptions {
    pub mesh: PathBuf,
    /// Candidate views: two rings of `views / 2` (one ring when odd).
    pub views: u32,
    /// Image width and height.
    pub size: u32,
    /// Timed passes over all views; the fastest is reported.
    pub passes: u32,
    /// Where to write the peer's inputs, if anywhere.
    pub export: Option<PathBuf>,
}

impl RaycastBenchOptions {
    pub fn new(mesh: impl Into<PathBuf>) -> Self {
        RaycastBenchOptions {
            mesh: mesh.into(),
            views: 16,
            size: 512,
            passes: 5,
            export: None,
        }
    }
}

/// The time of one way of tracing all views.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Timing {
    /// The fastest pass.
    pub wall: Duration,
    /// CPU time (all threads) per pass, averaged over the timed passes, where
    /// the platform tells it: on a shared machine wall time depends on the
    /// other users' load, CPU time much less.
    pub cpu: Option<Duration>,
}

impl Timing {
    fn measure(passes: u32, mut pass: impl FnMut()) -> Timing {
        let mut wall = Duration::MAX;
        let cpu_start = process_cpu_time();
        for _ in 0..passes {
            let start = Instant::now();
            pass();
            wall = wall.min(start.elapsed());
        }
        let cpu = cpu_start
            .zip(process_cpu_time())
            .map(|(start, end)| end.saturating_sub(start) / passes);
        Timing { wall, cpu }
    }

    /// Millions of rays per second of wall time, and per CPU-second.
    pub fn mrays(&self, rays: u64) -> (f64, Option<f64>) {
        let per = |d: Duration| rays as f64 / d.as_secs_f64() / 1e6;
        (per(self.wall), self.cpu.map(per))
    }
}

/// The measurements.
#[derive(Debug, Clone, PartialEq)]
pub struct RaycastReport {
    pub mesh: PathBuf,
    pub triangles: usize,
    pub views: usize,
    pub size: u32,
    pub threads: usize,
    pub build: Duration,
    pub rays: u64,
    pub hits: u64,
    /// The binned primary pass (what the masks use).
    pub binned: Timing,
    /// One BVH query per ray.
    pub per_ray: Timing,
    /// Rays for which the two found different triangles at different
    /// distances (0 unless something is wrong; equal-distance ties may differ).
    pub disagreements: u64,
}

/// This process's user + system CPU time, from `/proc/self/stat` (Linux).
fn process_cpu_time() -> Option<Duration> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // Fields after the parenthesised command name; utime and stime are the
    // 14th and 15th fields overall, in USER_HZ (100 per second) ticks.
    let rest = &stat[stat.rfind(')')? + 2..];
    let fields: Vec<&str> = rest.split_whitespace().collect();
    let ticks: u64 = fields.get(11)?.parse::<u64>().ok()? + fields.get(12)?.parse::<u64>().ok()?;
    Some(Duration::from_millis(ticks * 10))
}

impl fmt::Display for RaycastReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "mesh        {} ({} triangles)",
            self.mesh.display(),
            self.triangles
        )?;
        writeln!(f, "bvh build   {:.1} ms", self.build.as_secs_f64() * 1e3)?;
        writeln!(
            f,
            "rays        {} ({} views of {}x{}), {} hits, {} threads",
            self.rays, self.views, self.size, self.size, self.hits, self.threads
        )?;
        for (name, timing) in [("binned", &self.binned), ("per-ray bvh", &self.per_ray)] {
            let (wall, cpu) = timing.mrays(self.rays);
            write!(
                f,
                "{name:<11} {:.1} ms, {wall:.2} Mrays/s",
                timing.wall.as_secs_f64() * 1e3
            )?;
            if let Some(cpu) = cpu {
                write!(f, " ({cpu:.2} Mrays per CPU-second)")?;
            }
            writeln!(f)?;
        }
        write!(f, "disagree    {} rays", self.disagreements)
    }
}

/// Runs the benchmark (see the module docs).
pub fn raycast(options: &RaycastBenchOptions) -> Result<RaycastReport, GeometryError> {
    if options.views == 0 || options.size == 0 || options.passes == 0 {
        return Err(GeometryError::param(
            "views/size/passes",
            "must be positive",
        ));
    }
    let (mesh, _) = load(&options.mesh, &LoadOptions::default())?;
    let bvh = Bvh::new(&mesh);
    let grid = if options.views.is_multiple_of(2) {
        ViewGrid {
            azimuths: options.views / 2,
            resolution: options.size,
            ..ViewGrid::default()
        }
    } else {
        ViewGrid {
            elevations_deg: vec![DEFAULT_ELEVATIONS_DEG[1]],
            azimuths: options.views,
            resolution: options.size,
            ..ViewGrid::default()
        }
    };
    let (center, radius) = mesh.bounding_sphere();
    let views = grid.candidates(center, radius)?;

    // Untimed passes warm caches and give the hits to compare.
    let hits: Vec<Vec<Option<Hit>>> = views
        .iter()
        .map(|v| trace_primary(&bvh, &v.camera))
        .collect();
    let reference: Vec<Vec<Option<Hit>>> = views
        .iter()
        .map(|v| trace_primary_rays(&bvh, &v.camera))
        .collect();
    let disagreements = hits
        .iter()
        .flatten()
        .zip(reference.iter().flatten())
        .filter(|(a, b)| match (a, b) {
            (Some(a), Some(b)) => a.triangle != b.triangle && a.t != b.t,
            (None, None) => false,
            _ => true,
        })
        .count() as u64;
    let binned = Timing::measure(options.passes, || {
        for v in &views {
            std::hint::black_box(trace_primary(&bvh, &v.camera));
        }
    });
    let per_ray = Timing::measure(options.passes, || {
        for v in &views {
            std::hint::black_box(trace_primary_rays(&bvh, &v.camera));
        }
    });
    let ids: Vec<Vec<u32>> = hits
        .iter()
        .map(|view| {
            view.iter()
                .map(|h| h.map_or(NO_HIT, |h| h.triangle))
                .collect()
        })
        .collect();
    let pixels = u64::from(options.size).pow(2);
    let report = RaycastReport {
        mesh: options.mesh.clone(),
        triangles: mesh.triangle_count(),
        views: views.len(),
        size: options.size,
        threads: rayon::current_num_threads(),
        build: bvh.build_time(),
        rays: pixels * views.len() as u64,
        hits: ids.iter().flatten().filter(|&&t| t != NO_HIT).count() as u64,
        binned,
        per_ray,
        disagreements,
    };
    if let Some(dir) = &options.export {
        export(dir, &mesh, &views, &ids)?;
    }
    Ok(report)
}

fn export(
    dir: &Path,
    mesh: &super::mesh::Mesh,
    views: &[CandidateView],
    ids: &[Vec<u32>],
) -> Result<(), GeometryError> {
    std::fs::create_dir_all(dir).map_err(|e| GeometryError::io(dir, e))?;
    let write = |name: &str, bytes: &[u8]| {
        let path = dir.join(name);
        std::fs::write(&path, bytes).map_err(|e| GeometryError::io(path, e))
    };
    write("mesh.bin", &write_mesh(mesh))?;
    let mut rays = Vec::new();
    for v in views {
        let frame = v.camera.ray_frame();
        for y in 0..v.camera.height {
            for x in 0..v.camera.width {
                let ray = frame.ray(x as f32 + 0.5, y as f32 + 0.5);
                for c in ray
                    .origin
                    .to_array()
                    .into_iter()
                    .chain(ray.direction.to_array())
                {
                    rays.extend_from_slice(&c.to_le_bytes());
                }
            }
        }
    }
    write("rays.bin", &rays)?;
    let hits: Vec<u8> = ids.iter().flatten().flat_map(|t| t.to_le_bytes()).collect();
    write("hits.bin", &hits)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::mesh::test_data::sweethome3d_dir;

    #[test]
    fn bench_counts_and_exports_the_rays_it_traces() {
        let dir = tempfile::tempdir().unwrap();
        let options = RaycastBenchOptions {
            views: 3,
            size: 16,
            passes: 1,
            export: Some(dir.path().to_owned()),
            ..RaycastBenchOptions::new(sweethome3d_dir().join("table/table.obj"))
        };
        let report = raycast(&options).unwrap();
        assert_eq!(report.rays, 3 * 256);
        assert!(report.hits > 0 && report.hits < report.rays);
        let rays = std::fs::read(dir.path().join("rays.bin")).unwrap();
        assert_eq!(rays.len() as u64, report.rays * 24);
        let hits = std::fs::read(dir.path().join("hits.bin")).unwrap();
        let hit_count = hits.chunks_exact(4).filter(|b| b != &[0xff; 4]).count() as u64;
        assert_eq!(hit_count, report.hits);
        let mesh = crate::geometry::meshfile::read_mesh_file(&dir.path().join("mesh.bin")).unwrap();
        assert_eq!(mesh.triangle_count(), report.triangles);
        assert_eq!(report.disagreements, 0);
        assert!(report.to_string().contains("Mrays/s"));
    }
}
