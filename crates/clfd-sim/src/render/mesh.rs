//! Tessellation of the scene's shapes into triangles, and the low level of detail's mesh
//! simplification.

use std::collections::HashMap;
use std::f32::consts::{PI, TAU};

use rapier3d::glamx::Vec3;

use crate::scene::{Lod, VisualShape};

pub(super) const SEGMENTS: usize = 8;

/// Corners (position, normal) of triangles, three per triangle.
type Triangles = Vec<([f32; 3], [f32; 3])>;

/// At [`Lod::Low`] a mesh keeps about this fraction of its triangles...
const LOW_MESH_RATIO: f32 = 0.15;
/// ...unless that would move its surface by more than this fraction of its extent.
const LOW_MESH_ERROR: f32 = 0.02;

/// `tris` with fewer triangles (meshoptimizer's quadric simplifier on the welded mesh, flat
/// normals recomputed), for the low level of detail: a collision mesh's triangles cost
/// llvmpipe per-triangle setup and vertex work in every view, and at 128 px most are smaller
/// than a pixel.
fn simplified(tris: Triangles) -> Triangles {
    let mut welded: HashMap<[u32; 3], u32> = HashMap::new();
    let mut positions: Vec<[f32; 3]> = Vec::new();
    let indices: Vec<u32> = tris
        .iter()
        .map(|(p, _)| {
            *welded.entry(p.map(f32::to_bits)).or_insert_with(|| {
                positions.push(*p);
                (positions.len() - 1) as u32
            })
        })
        .collect();
    let Ok(adapter) = meshopt::VertexDataAdapter::new(bytemuck::cast_slice(&positions), 12, 0)
    else {
        return tris;
    };
    let target = ((indices.len() as f32 * LOW_MESH_RATIO) as usize / 3 * 3).max(3);
    let kept = meshopt::simplify(
        &indices,
        &adapter,
        target,
        LOW_MESH_ERROR,
        meshopt::SimplifyOptions::None,
        None,
    );
    if kept.is_empty() {
        return tris;
    }
    kept.chunks_exact(3)
        .flat_map(|t| {
            let p = [0, 1, 2].map(|i| Vec3::from_array(positions[t[i] as usize]));
            let n = (p[1] - p[0]).cross(p[2] - p[0]).normalize_or_zero();
            p.map(|q| (q.to_array(), n.to_array()))
        })
        .collect()
}

/// Triangles (counter-clockwise seen from outside) of a shape in its own frame; meshes are
/// simplified at [`Lod::Low`].
pub(super) fn tessellate(
    shape: &VisualShape,
    lod_segments: usize,
    lod: Lod,
) -> Result<Triangles, String> {
    let mut tris = Vec::new();
    let mut quad = |a: Vec3, b: Vec3, c: Vec3, d: Vec3, na: Vec3, nb: Vec3, nc: Vec3, nd: Vec3| {
        for (p, n) in [(a, na), (b, nb), (c, nc), (a, na), (c, nc), (d, nd)] {
            tris.push((p.to_array(), n.to_array()));
        }
    };
    match shape {
        VisualShape::Cuboid { half_extents: h } => {
            let h = Vec3::from_array(*h);
            for axis in 0..3 {
                for sign in [-1.0f32, 1.0] {
                    let mut n = Vec3::ZERO;
                    n[axis] = sign;
                    let (u, v) = (
                        Vec3::from_array(basis((axis + 1) % 3)),
                        Vec3::from_array(basis((axis + 2) % 3)),
                    );
                    let (u, v) = if sign > 0.0 { (u, v) } else { (v, u) };
                    let c = n * h;
                    let (du, dv) = (u * h, v * h);
                    quad(
                        c - du - dv,
                        c + du - dv,
                        c + du + dv,
                        c - du + dv,
                        n,
                        n,
                        n,
                        n,
                    );
                }
            }
        }
        VisualShape::Sphere { radius } => {
            sphere_band(
                &mut quad,
                *radius,
                0.0,
                0.0,
                -PI / 2.0,
                PI / 2.0,
                lod_segments,
            );
        }
        VisualShape::Capsule {
            half_height,
            radius,
        } => {
            cylinder_side(&mut quad, *radius, *half_height, lod_segments);
            sphere_band(
                &mut quad,
                *radius,
                *half_height,
                0.0,
                0.0,
                PI / 2.0,
                lod_segments,
            );
            sphere_band(
                &mut quad,
                *radius,
                -*half_height,
                0.0,
                -PI / 2.0,
                0.0,
                lod_segments,
            );
        }
        VisualShape::Cylinder {
            half_height,
            radius,
        } => {
            cylinder_side(&mut quad, *radius, *half_height, lod_segments);
            for (z, n) in [(*half_height, Vec3::Z), (-*half_height, -Vec3::Z)] {
                for i in 0..lod_segments {
                    let (a0, a1) = (
                        TAU * i as f32 / lod_segments as f32,
                        TAU * (i + 1) as f32 / lod_segments as f32,
                    );
                    let p0 = Vec3::new(radius * a0.cos(), radius * a0.sin(), z);
                    let p1 = Vec3::new(radius * a1.cos(), radius * a1.sin(), z);
                    let c = Vec3::new(0.0, 0.0, z);
                    let (p0, p1) = if n.z > 0.0 { (p0, p1) } else { (p1, p0) };
                    quad(c, p0, p1, p1, n, n, n, n);
                }
            }
        }
        VisualShape::Mesh { path, scale } => {
            let scene = mesh_loader::Loader::default()
                .load(path)
                .map_err(|e| format!("mesh {}: {e}", path.display()))?;
            let s = Vec3::from_array(*scale);
            for mesh in &scene.meshes {
                for face in &mesh.faces {
                    let p = face.map(|i| Vec3::from_array(mesh.vertices[i as usize]) * s);
                    let n = (p[1] - p[0]).cross(p[2] - p[0]).normalize_or_zero();
                    for q in p {
                        tris.push((q.to_array(), n.to_array()));
                    }
                }
            }
            if tris.is_empty() {
                return Err(format!("mesh {} has no triangles", path.display()));
            }
            if lod == Lod::Low {
                tris = simplified(tris);
            }
        }
    }
    Ok(tris)
}

fn basis(axis: usize) -> [f32; 3] {
    let mut b = [0.0; 3];
    b[axis] = 1.0;
    b
}

type QuadFn<'a> = dyn FnMut(Vec3, Vec3, Vec3, Vec3, Vec3, Vec3, Vec3, Vec3) + 'a;

fn cylinder_side(quad: &mut QuadFn<'_>, r: f32, h: f32, n: usize) {
    for i in 0..n {
        let (a0, a1) = (TAU * i as f32 / n as f32, TAU * (i + 1) as f32 / n as f32);
        let (n0, n1) = (
            Vec3::new(a0.cos(), a0.sin(), 0.0),
            Vec3::new(a1.cos(), a1.sin(), 0.0),
        );
        let up = Vec3::new(0.0, 0.0, h);
        quad(
            n0 * r - up,
            n1 * r - up,
            n1 * r + up,
            n0 * r + up,
            n0,
            n1,
            n1,
            n0,
        );
    }
}

/// Latitudes `lat0..lat1` of a sphere of radius `r` centred at `(0, 0, z)`.
fn sphere_band(
    quad: &mut QuadFn<'_>,
    r: f32,
    z: f32,
    _unused: f32,
    lat0: f32,
    lat1: f32,
    n: usize,
) {
    let rings = (n / 4).max(2);
    let centre = Vec3::new(0.0, 0.0, z);
    let point =
        |lat: f32, lon: f32| Vec3::new(lat.cos() * lon.cos(), lat.cos() * lon.sin(), lat.sin());
    for j in 0..rings {
        let (t0, t1) = (
            lat0 + (lat1 - lat0) * j as f32 / rings as f32,
            lat0 + (lat1 - lat0) * (j + 1) as f32 / rings as f32,
        );
        for i in 0..n {
            let (l0, l1) = (TAU * i as f32 / n as f32, TAU * (i + 1) as f32 / n as f32);
            let (a, b, c, d) = (point(t0, l0), point(t0, l1), point(t1, l1), point(t1, l0));
            quad(
                centre + a * r,
                centre + b * r,
                centre + c * r,
                centre + d * r,
                a,
                b,
                c,
                d,
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A unit sphere as a fine mesh would come from an STL file: 128 x 32 bands.
    fn fine_sphere() -> Triangles {
        let mut tris = Vec::new();
        let mut quad = |a: Vec3, b: Vec3, c: Vec3, d: Vec3, _: Vec3, _: Vec3, _: Vec3, _: Vec3| {
            for p in [a, b, c, a, c, d] {
                tris.push((p.to_array(), p.normalize().to_array()));
            }
        };
        sphere_band(&mut quad, 1.0, 0.0, 0.0, -PI / 2.0, PI / 2.0, 128);
        tris.retain(|(p, _)| p.iter().all(|v| v.is_finite()));
        tris
    }

    #[test]
    fn low_detail_meshes_keep_a_fraction_of_their_triangles_and_their_shape() {
        let fine = fine_sphere();
        let coarse = simplified(fine.clone());
        let (before, after) = (fine.len() / 3, coarse.len() / 3);
        assert!(
            after <= before * 2 / 5 && after > 20,
            "{before} -> {after} triangles"
        );
        for (p, n) in &coarse {
            let r = Vec3::from_array(*p).length();
            assert!((r - 1.0).abs() < 0.05, "corner at radius {r}");
            let n = Vec3::from_array(*n);
            assert!(
                (n.length() - 1.0).abs() < 1e-4 || n == Vec3::ZERO,
                "normal {n}"
            );
        }
    }
}
