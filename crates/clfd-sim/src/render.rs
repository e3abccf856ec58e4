//! Headless rendering of the world's cameras with wgpu: no window, no display server.
//!
//! The whole scene is one static vertex buffer in which every vertex carries the index of the
//! visual it belongs to; each frame uploads one transform per visual and one view-projection
//! per camera, and draws all requested cameras into stacked viewports of one colour + depth
//! target in a single render pass, with a single copy and a single readback. On llvmpipe the
//! cost is geometry, so the robot is drawn at a level of detail ([`Lod`]).

use std::collections::HashMap;
use std::f32::consts::{PI, TAU};

use bytemuck::{Pod, Zeroable};
use rapier3d::glamx::{Mat3, Mat4, Quat, Vec3, Vec4};
use rapier3d::math::Pose;

use crate::config::{CameraConfig, CameraMount, RenderConfig};
use crate::scene::{Lod, Scene, VisualShape};
use crate::world::SplitMix64;
use crate::{SimError, World};

/// Largest width or height accepted for one view.
pub const MAX_RESOLUTION: u32 = 4096;

/// Gives the process a private `XDG_RUNTIME_DIR` when it has none (or one it cannot write).
/// Mesa's Vulkan driver prints `error: XDG_RUNTIME_DIR is invalid or not set` twice per
/// process otherwise, which users read as a failure; headless rendering never needs one.
/// Call it while the process has one thread (start of `main`, module import): it sets an
/// environment variable. Idempotent.
pub fn ensure_runtime_dir() {
    let usable = std::env::var_os("XDG_RUNTIME_DIR").is_some_and(|dir| {
        std::fs::metadata(&dir).is_ok_and(|m| m.is_dir() && !m.permissions().readonly())
    });
    if usable {
        return;
    }
    let user = std::env::var("USER").unwrap_or_else(|_| "user".into());
    let dir = std::env::temp_dir().join(format!("clfd-runtime-{user}"));
    if std::fs::create_dir_all(&dir).is_ok() {
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let _ = std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o700));
        }
        std::env::set_var("XDG_RUNTIME_DIR", &dir);
    }
}
const CAMERA_SLOT: u64 = 256;
const COLOR_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Rgba8Unorm;
const DEPTH_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Depth32Float;
/// Linear view depth, written beside the colour so that every backend can read it back
/// (GL cannot copy depth textures).
const DISTANCE_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::R32Float;
const SEGMENTS: usize = 8;

/// One rendered view: `height x width x 3` RGB bytes, row-major, top row first.
#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    pub camera: String,
    pub width: u32,
    pub height: u32,
    pub rgb: Vec<u8>,
    /// With [`Renderer::set_depth`]: `height x width` distances along the camera's view axis,
    /// metres; 0 where nothing was drawn.
    pub depth: Option<Vec<f32>>,
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct Vertex {
    position: [f32; 3],
    normal: [f32; 3],
    visual: u32,
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct VisualUniform {
    model: [[f32; 4]; 4],
    colour: [f32; 4],
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct CameraUniform {
    view_proj: [[f32; 4]; 4],
    light_direction: [f32; 4],
    /// ambient, light intensity, unused, unused
    light: [f32; 4],
}

// Lighting is per vertex, which llvmpipe shades far fewer times than pixels. Meshes and boxes
// have face normals, so their pixels come out the same as with per-pixel lighting; only
// curved primitives (the bundled Panda's capsules) shade a little differently.
const SHADER: &str = r#"
struct Camera { view_proj: mat4x4<f32>, light_direction: vec4<f32>, light: vec4<f32> };
struct Visual { model: mat4x4<f32>, colour: vec4<f32> };
@group(0) @binding(0) var<uniform> camera: Camera;
@group(0) @binding(1) var<storage, read> visuals: array<Visual>;

struct VsOut {
    @builtin(position) position: vec4<f32>,
    @location(0) colour: vec3<f32>,
    @location(1) distance: f32,
};

struct FsOut {
    @location(0) colour: vec4<f32>,
    @location(1) distance: f32,
};

@vertex
fn vs_main(@location(0) position: vec3<f32>, @location(1) normal: vec3<f32>,
           @location(2) visual: u32) -> VsOut {
    let v = visuals[visual];
    var out: VsOut;
    out.position = camera.view_proj * v.model * vec4<f32>(position, 1.0);
    out.distance = out.position.w;
    let n = (v.model * vec4<f32>(normal, 0.0)).xyz;
    let lambert = max(dot(normalize(n), -normalize(camera.light_direction.xyz)), 0.0);
    out.colour = v.colour.rgb * (camera.light.x + camera.light.y * lambert);
    return out;
}

@fragment
fn fs_colour(in: VsOut) -> @location(0) vec4<f32> {
    return vec4<f32>(in.colour, 1.0);
}

@fragment
fn fs_depth(in: VsOut) -> FsOut {
    var out: FsOut;
    out.colour = vec4<f32>(in.colour, 1.0);
    out.distance = in.distance;
    return out;
}
"#;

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
fn tessellate(shape: &VisualShape, lod_segments: usize, lod: Lod) -> Result<Triangles, String> {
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

/// Right-handed view matrix: the camera looks down its -z.
fn look_at(eye: Vec3, target: Vec3, up: Vec3) -> Mat4 {
    let f = (target - eye).normalize();
    let s = f.cross(up).normalize();
    let u = s.cross(f);
    Mat4::from_cols(
        Vec4::new(s.x, u.x, -f.x, 0.0),
        Vec4::new(s.y, u.y, -f.y, 0.0),
        Vec4::new(s.z, u.z, -f.z, 0.0),
        Vec4::new(-s.dot(eye), -u.dot(eye), f.dot(eye), 1.0),
    )
}

/// Right-handed perspective projection to wgpu's clip space (depth in [0, 1]).
fn perspective(fov_y: f32, aspect: f32, near: f32, far: f32) -> Mat4 {
    let h = 1.0 / (fov_y / 2.0).tan();
    let r = far / (near - far);
    Mat4::from_cols(
        Vec4::new(h / aspect, 0.0, 0.0, 0.0),
        Vec4::new(0.0, h, 0.0, 0.0),
        Vec4::new(0.0, 0.0, r, -1.0),
        Vec4::new(0.0, 0.0, r * near, 0.0),
    )
}

fn mat(pose: &Pose) -> [[f32; 4]; 4] {
    pose.to_mat4().to_cols_array_2d()
}

struct Target {
    colour: wgpu::Texture,
    distance: wgpu::Texture,
    depth: wgpu::TextureView,
    readback: wgpu::Buffer,
    distance_readback: wgpu::Buffer,
    /// Bytes per row of both readbacks (colour and distance are 4 bytes per pixel).
    padded_row: u32,
}

/// Renders a [`World`]'s cameras. Build once per world (it uploads the world's geometry).
pub struct Renderer {
    device: wgpu::Device,
    queue: wgpu::Queue,
    colour_pipeline: wgpu::RenderPipeline,
    depth_pipeline: wgpu::RenderPipeline,
    bind_group: wgpu::BindGroup,
    vertices: wgpu::Buffer,
    index_buffer: wgpu::Buffer,
    index_count: u32,
    visual_buffer: wgpu::Buffer,
    camera_buffer: wgpu::Buffer,
    scene: Scene,
    cameras: Vec<CameraConfig>,
    max_cameras: usize,
    targets: HashMap<(u32, u32, u32), Target>,
    adapter: String,
    settings: RenderConfig,
    with_depth: bool,
}

/// Lighting, colours and camera offsets of one frame: the config's, or drawn from the reset
/// seed when domain randomization is on.
struct Look {
    light_direction: Vec3,
    light_intensity: f32,
    ambient: f32,
    table_colour: [f32; 3],
    background: [f32; 3],
    /// Per configured camera: eye and target offsets.
    camera_offsets: Vec<(Vec3, Vec3)>,
}

/// The config's backend list, else `WGPU_BACKEND`, else Vulkan and GL.
fn backends(config: Option<&str>) -> wgpu::Backends {
    match config
        .map(str::to_owned)
        .or_else(|| std::env::var("WGPU_BACKEND").ok())
    {
        Some(list) => wgpu::Backends::from_comma_list(&list),
        None => wgpu::Backends::VULKAN | wgpu::Backends::GL,
    }
}

impl Renderer {
    /// Finds an adapter (a GPU if there is one, else llvmpipe through Vulkan or GL/EGL; the
    /// `WGPU_BACKEND` variable chooses, e.g. `vulkan` or `gl`), logs it once to stderr, and
    /// uploads the world's scene.
    pub fn new(world: &World) -> Result<Self, SimError> {
        let backends = backends(world.config().render.backends.as_deref());
        let mut descriptor = wgpu::InstanceDescriptor::new_without_display_handle();
        descriptor.backends = backends;
        let instance = wgpu::Instance::new(descriptor);
        let adapter = pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions {
            power_preference: wgpu::PowerPreference::HighPerformance,
            force_fallback_adapter: false,
            compatible_surface: None,
            apply_limit_buckets: false,
        }))
        .map_err(|e| SimError::NoAdapter {
            backends: format!("{backends:?}"),
            reason: e.to_string(),
        })?;
        let info = adapter.get_info();
        let adapter_name = format!("{} ({:?}, {:?})", info.name, info.backend, info.device_type);
        log_adapter_once(&adapter_name);
        let limits = wgpu::Limits::downlevel_defaults().using_resolution(adapter.limits());
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("clfd renderer"),
            required_features: wgpu::Features::empty(),
            required_limits: limits.clone(),
            ..Default::default()
        }))
        .map_err(|e| SimError::Render(format!("cannot open {adapter_name}: {e}")))?;

        let config = world.config();
        let lod = config
            .render
            .lod
            .unwrap_or(if info.device_type == wgpu::DeviceType::Cpu {
                Lod::Low
            } else {
                Lod::Full
            });
        let scene = world.scene(lod);
        let mut vertex_data = Vec::new();
        for (i, visual) in scene.visuals.iter().enumerate() {
            let tris = tessellate(&visual.shape, SEGMENTS, lod).map_err(SimError::Render)?;
            vertex_data.extend(tris.into_iter().map(|(position, normal)| Vertex {
                position,
                normal,
                visual: i as u32,
            }));
        }
        // Shared corners are drawn once: llvmpipe's cost is vertex work.
        let mut unique: HashMap<[u32; 7], u32> = HashMap::new();
        let mut vertex_list: Vec<Vertex> = Vec::new();
        let indices: Vec<u32> = vertex_data
            .iter()
            .map(|v| {
                let key: [u32; 7] = bytemuck::cast(*v);
                *unique.entry(key).or_insert_with(|| {
                    vertex_list.push(*v);
                    (vertex_list.len() - 1) as u32
                })
            })
            .collect();
        use wgpu::util::DeviceExt;
        let vertices = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("scene vertices"),
            contents: bytemuck::cast_slice(&vertex_list),
            usage: wgpu::BufferUsages::VERTEX,
        });
        let index_buffer = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("scene indices"),
            contents: bytemuck::cast_slice(&indices),
            usage: wgpu::BufferUsages::INDEX,
        });
        let visual_buffer = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("visual transforms"),
            size: (scene.visuals.len().max(1) * std::mem::size_of::<VisualUniform>()) as u64,
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let max_cameras = config.cameras.len().max(1);
        let camera_buffer = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("cameras"),
            size: CAMERA_SLOT * max_cameras as u64,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("scene layout"),
            entries: &[
                wgpu::BindGroupLayoutEntry {
                    binding: 0,
                    visibility: wgpu::ShaderStages::VERTEX_FRAGMENT,
                    ty: wgpu::BindingType::Buffer {
                        ty: wgpu::BufferBindingType::Uniform,
                        has_dynamic_offset: true,
                        min_binding_size: wgpu::BufferSize::new(
                            std::mem::size_of::<CameraUniform>() as u64,
                        ),
                    },
                    count: None,
                },
                wgpu::BindGroupLayoutEntry {
                    binding: 1,
                    visibility: wgpu::ShaderStages::VERTEX,
                    ty: wgpu::BindingType::Buffer {
                        ty: wgpu::BufferBindingType::Storage { read_only: true },
                        has_dynamic_offset: false,
                        min_binding_size: None,
                    },
                    count: None,
                },
            ],
        });
        let bind_group = device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("scene bind group"),
            layout: &layout,
            entries: &[
                wgpu::BindGroupEntry {
                    binding: 0,
                    resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                        buffer: &camera_buffer,
                        offset: 0,
                        size: wgpu::BufferSize::new(std::mem::size_of::<CameraUniform>() as u64),
                    }),
                },
                wgpu::BindGroupEntry {
                    binding: 1,
                    resource: visual_buffer.as_entire_binding(),
                },
            ],
        });
        let shader = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("scene shader"),
            source: wgpu::ShaderSource::Wgsl(SHADER.into()),
        });
        let pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("scene pipeline layout"),
            bind_group_layouts: &[Some(&layout)],
            immediate_size: 0,
        });
        // Without depth the distance target is left out: llvmpipe would shade and store it.
        let pipeline = |entry: &str, targets: &[Option<wgpu::ColorTargetState>]| {
            device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
                label: Some("scene pipeline"),
                layout: Some(&pipeline_layout),
                vertex: wgpu::VertexState {
                    module: &shader,
                    entry_point: Some("vs_main"),
                    compilation_options: Default::default(),
                    buffers: &[Some(wgpu::VertexBufferLayout {
                        array_stride: std::mem::size_of::<Vertex>() as u64,
                        step_mode: wgpu::VertexStepMode::Vertex,
                        attributes: &wgpu::vertex_attr_array![0 => Float32x3, 1 => Float32x3, 2 => Uint32],
                    })],
                },
                primitive: wgpu::PrimitiveState {
                    cull_mode: Some(wgpu::Face::Back),
                    ..Default::default()
                },
                depth_stencil: Some(wgpu::DepthStencilState {
                    format: DEPTH_FORMAT,
                    depth_write_enabled: Some(true),
                    depth_compare: Some(wgpu::CompareFunction::Less),
                    stencil: Default::default(),
                    bias: Default::default(),
                }),
                multisample: Default::default(),
                fragment: Some(wgpu::FragmentState {
                    module: &shader,
                    entry_point: Some(entry),
                    compilation_options: Default::default(),
                    targets,
                }),
                multiview_mask: None,
                cache: None,
            })
        };
        let colour_pipeline = pipeline("fs_colour", &[Some(COLOR_FORMAT.into())]);
        let depth_pipeline = pipeline(
            "fs_depth",
            &[Some(COLOR_FORMAT.into()), Some(DISTANCE_FORMAT.into())],
        );
        Ok(Self {
            max_cameras,
            device,
            queue,
            colour_pipeline,
            depth_pipeline,
            bind_group,
            index_count: indices.len() as u32,
            vertices,
            index_buffer,
            visual_buffer,
            camera_buffer,
            scene,
            cameras: config.cameras.clone(),
            targets: HashMap::new(),
            adapter: adapter_name,
            settings: config.render.clone(),
            with_depth: false,
        })
    }

    /// Whether images also carry linear depth ([`Image::depth`]); off by default.
    pub fn set_depth(&mut self, on: bool) {
        self.with_depth = on;
    }

    /// The adapter in use, e.g. `llvmpipe (LLVM 15.0.6, 256 bits) (Vulkan, Cpu)`.
    pub fn adapter(&self) -> &str {
        &self.adapter
    }

    /// The level of detail the robot is drawn at.
    pub fn lod(&self) -> Lod {
        self.scene.lod
    }

    /// Triangles drawn per view.
    pub fn triangles(&self) -> u32 {
        self.index_count / 3
    }

    /// The names of the configured cameras.
    pub fn camera_names(&self) -> Vec<&str> {
        self.cameras.iter().map(|c| c.name.as_str()).collect()
    }

    fn look(&self, world: &World) -> Look {
        let r = &self.settings;
        let table = world.config().table.colour;
        let mut look = Look {
            light_direction: Vec3::from_array(r.light_direction).normalize_or_zero(),
            light_intensity: r.light_intensity,
            ambient: r.ambient,
            table_colour: table,
            background: r.background,
            camera_offsets: vec![(Vec3::ZERO, Vec3::ZERO); self.cameras.len()],
        };
        let Some(dr) = &r.randomization else {
            return look;
        };
        let mut rng = SplitMix64(world.seed() ^ 0x6c6f_6f6b_5f64_725f);
        let mut jitter = |amount: f32| rng.uniform([-amount, amount]);
        let axis = Vec3::new(jitter(1.0), jitter(1.0), jitter(1.0)).normalize_or_zero();
        let angle = jitter(dr.light_direction);
        look.light_direction = (rapier3d::math::Rotation::from_axis_angle(axis, angle)
            * look.light_direction)
            .normalize_or_zero();
        look.table_colour = table.map(|c| (c + jitter(dr.table_colour)).clamp(0.0, 1.0));
        look.background = r
            .background
            .map(|c| (c + jitter(dr.background)).clamp(0.0, 1.0));
        for offsets in &mut look.camera_offsets {
            let p = dr.camera_position;
            *offsets = (
                Vec3::new(jitter(p), jitter(p), jitter(p)),
                Vec3::new(jitter(p), jitter(p), jitter(p)),
            );
        }
        let [low, high] = dr.light_intensity;
        look.light_intensity *= low + (high - low) * (jitter(0.5) + 0.5);
        look
    }

    /// Where a world point lands in `camera`'s `width x height` image: (column, row) from the
    /// top-left, or `None` when it is behind the camera or outside the image.
    pub fn project(
        &self,
        world: &World,
        camera: &str,
        point: [f32; 3],
        width: u32,
        height: u32,
    ) -> Option<(u32, u32)> {
        let index = self.cameras.iter().position(|c| c.name == camera)?;
        let look = self.look(world);
        let clip = self.view_proj(index, &look, world, width as f32 / height as f32)
            * Vec4::new(point[0], point[1], point[2], 1.0);
        if clip.w <= 0.0 {
            return None;
        }
        let (x, y) = (clip.x / clip.w, clip.y / clip.w);
        if x.abs() > 1.0 || y.abs() > 1.0 {
            return None;
        }
        let col = ((x + 1.0) / 2.0 * width as f32) as u32;
        let row = ((1.0 - y) / 2.0 * height as f32) as u32;
        Some((col.min(width - 1), row.min(height - 1)))
    }

    /// Eye, target and up of camera `index` in the world, now (domain randomization
    /// included).
    fn eye_target_up(&self, index: usize, look: &Look, world: &World) -> (Vec3, Vec3, Vec3) {
        let camera = &self.cameras[index];
        let (eye_offset, target_offset) = look.camera_offsets[index];
        let mount = match camera.mount {
            CameraMount::World => Pose::IDENTITY,
            CameraMount::Hand => world.hand_pose(),
        };
        let eye = mount.transform_point(Vec3::from_array(camera.eye) + eye_offset);
        let target = mount.transform_point(Vec3::from_array(camera.target) + target_offset);
        let up = mount.transform_vector(Vec3::from_array(camera.up));
        (eye, target, up)
    }

    fn view_proj(&self, index: usize, look: &Look, world: &World, aspect: f32) -> Mat4 {
        let camera = &self.cameras[index];
        let (eye, target, up) = self.eye_target_up(index, look, world);
        perspective(camera.fov_y.to_radians(), aspect, camera.near, camera.far)
            * look_at(eye, target, up)
    }

    /// Every configured camera's optical frame in the world, now (as rendered, domain
    /// randomization included): x right and y down in the image, z forward, the convention
    /// of `foxglove.CameraCalibration` and OpenCV.
    pub fn camera_frames(&self, world: &World) -> Vec<(&str, Pose)> {
        let look = self.look(world);
        (0..self.cameras.len())
            .map(|index| {
                let (eye, target, up) = self.eye_target_up(index, &look, world);
                let forward = (target - eye).normalize();
                let right = forward.cross(up).normalize();
                let down = forward.cross(right);
                let rotation = Quat::from_mat3(&Mat3::from_cols(right, down, forward));
                (
                    self.cameras[index].name.as_str(),
                    Pose::from_parts(eye, rotation.normalize()),
                )
            })
            .collect()
    }

    /// The pinhole intrinsics of `camera` in a `width x height` image (pixel centres at
    /// integer coordinates), or `None` for an unknown camera.
    pub fn camera_intrinsics(
        &self,
        camera: &str,
        width: u32,
        height: u32,
    ) -> Option<clfd_data::CameraIntrinsics> {
        let camera = self.cameras.iter().find(|c| c.name == camera)?;
        // The projection scales y by 1 / tan(fov_y / 2) over the half height and x the same
        // over the half width divided by the aspect: square pixels.
        let f = f64::from(height) / 2.0 / (f64::from(camera.fov_y).to_radians() / 2.0).tan();
        Some(clfd_data::CameraIntrinsics {
            fx: f,
            fy: f,
            cx: f64::from(width) / 2.0 - 0.5,
            cy: f64::from(height) / 2.0 - 0.5,
        })
    }

    fn target(&mut self, width: u32, height: u32, views: u32) -> &Target {
        self.targets
            .entry((width, height, views))
            .or_insert_with(|| {
                let size = wgpu::Extent3d {
                    width,
                    height: height * views,
                    depth_or_array_layers: 1,
                };
                let colour = self.device.create_texture(&wgpu::TextureDescriptor {
                    label: Some("colour target"),
                    size,
                    mip_level_count: 1,
                    sample_count: 1,
                    dimension: wgpu::TextureDimension::D2,
                    format: COLOR_FORMAT,
                    usage: wgpu::TextureUsages::RENDER_ATTACHMENT | wgpu::TextureUsages::COPY_SRC,
                    view_formats: &[],
                });
                let distance = self.device.create_texture(&wgpu::TextureDescriptor {
                    label: Some("distance target"),
                    size,
                    mip_level_count: 1,
                    sample_count: 1,
                    dimension: wgpu::TextureDimension::D2,
                    format: DISTANCE_FORMAT,
                    usage: wgpu::TextureUsages::RENDER_ATTACHMENT | wgpu::TextureUsages::COPY_SRC,
                    view_formats: &[],
                });
                let depth = self
                    .device
                    .create_texture(&wgpu::TextureDescriptor {
                        label: Some("depth target"),
                        size,
                        mip_level_count: 1,
                        sample_count: 1,
                        dimension: wgpu::TextureDimension::D2,
                        format: DEPTH_FORMAT,
                        usage: wgpu::TextureUsages::RENDER_ATTACHMENT,
                        view_formats: &[],
                    })
                    .create_view(&Default::default());
                let padded_row = (width * 4).div_ceil(wgpu::COPY_BYTES_PER_ROW_ALIGNMENT)
                    * wgpu::COPY_BYTES_PER_ROW_ALIGNMENT;
                let buffer = |label| {
                    self.device.create_buffer(&wgpu::BufferDescriptor {
                        label: Some(label),
                        size: padded_row as u64 * (height * views) as u64,
                        usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                        mapped_at_creation: false,
                    })
                };
                Target {
                    colour,
                    distance,
                    depth,
                    readback: buffer("colour readback"),
                    distance_readback: buffer("distance readback"),
                    padded_row,
                }
            })
    }

    /// Starts rendering `cameras` (empty = all) of the world as it is now and returns at
    /// once; [`Renderer::finish`] waits for the images. Step the world in between to overlap
    /// physics with rendering: the images show the world at `begin`.
    pub fn begin(
        &mut self,
        world: &World,
        cameras: &[&str],
        width: u32,
        height: u32,
    ) -> Result<PendingFrame, SimError> {
        if width == 0 || height == 0 || width > MAX_RESOLUTION || height > MAX_RESOLUTION {
            return Err(SimError::Resolution {
                width,
                height,
                max: MAX_RESOLUTION,
            });
        }
        let chosen: Vec<usize> = if cameras.is_empty() {
            (0..self.cameras.len()).collect()
        } else {
            cameras
                .iter()
                .map(|name| {
                    self.cameras
                        .iter()
                        .position(|c| c.name == *name)
                        .ok_or_else(|| SimError::UnknownCamera {
                            name: (*name).to_owned(),
                            known: self.camera_names().join(", "),
                        })
                })
                .collect::<Result<_, _>>()?
        };
        let look = self.look(world);
        let poses = world.visual_poses(&self.scene);
        let uniforms: Vec<VisualUniform> = poses
            .iter()
            .zip(&self.scene.visuals)
            .map(|(pose, v)| {
                let c = if v.name == "table" {
                    look.table_colour
                } else {
                    v.colour
                };
                VisualUniform {
                    model: mat(pose),
                    colour: [c[0], c[1], c[2], 1.0],
                }
            })
            .collect();
        self.queue
            .write_buffer(&self.visual_buffer, 0, bytemuck::cast_slice(&uniforms));
        // Antialiasing renders `factor` times larger and averages factor x factor blocks.
        let factor = if self.settings.antialias { 2 } else { 1 };
        let (width, height) = (width * factor, height * factor);
        // Views are stacked in one target; beyond the adapter's texture size, in batches.
        let max_dim = self.device.limits().max_texture_dimension_2d;
        let per_batch = ((max_dim / height) as usize).clamp(1, self.max_cameras);
        let batches: Vec<Vec<usize>> = chosen.chunks(per_batch).map(<[_]>::to_vec).collect();
        let mut done = Vec::new();
        for (i, batch) in batches.iter().enumerate() {
            self.submit(world, &look, batch, width, height);
            if i + 1 < batches.len() {
                done.extend(self.read(batch, width, height, self.with_depth)?);
            }
        }
        Ok(PendingFrame {
            done,
            last: batches.into_iter().last().unwrap_or_default(),
            with_depth: self.with_depth,
            width,
            height,
            factor,
        })
    }

    /// Waits for the frame started by [`Renderer::begin`] and returns its images.
    pub fn finish(&mut self, frame: PendingFrame) -> Result<Vec<Image>, SimError> {
        let mut images = frame.done;
        if !frame.last.is_empty() {
            images.extend(self.read(&frame.last, frame.width, frame.height, frame.with_depth)?);
        }
        Ok(images
            .into_iter()
            .map(|i| downsample(i, frame.factor))
            .collect())
    }

    /// Renders `cameras` (names from the config; empty = all) at `width x height`.
    pub fn render(
        &mut self,
        world: &World,
        cameras: &[&str],
        width: u32,
        height: u32,
    ) -> Result<Vec<Image>, SimError> {
        let frame = self.begin(world, cameras, width, height)?;
        self.finish(frame)
    }

    fn submit(&mut self, world: &World, look: &Look, cameras: &[usize], width: u32, height: u32) {
        let aspect = width as f32 / height as f32;
        let mut slots = vec![0u8; CAMERA_SLOT as usize * cameras.len()];
        for (i, &camera) in cameras.iter().enumerate() {
            let d = look.light_direction;
            let uniform = CameraUniform {
                view_proj: self
                    .view_proj(camera, look, world, aspect)
                    .to_cols_array_2d(),
                light_direction: [d.x, d.y, d.z, 0.0],
                light: [look.ambient, look.light_intensity, 0.0, 0.0],
            };
            let at = i * CAMERA_SLOT as usize;
            slots[at..at + std::mem::size_of::<CameraUniform>()]
                .copy_from_slice(bytemuck::bytes_of(&uniform));
        }
        self.queue.write_buffer(&self.camera_buffer, 0, &slots);
        let views = cameras.len() as u32;
        let background = wgpu::Color {
            r: look.background[0] as f64,
            g: look.background[1] as f64,
            b: look.background[2] as f64,
            a: 1.0,
        };
        self.target(width, height, views);
        let target = &self.targets[&(width, height, views)];
        let colour_view = target.colour.create_view(&Default::default());
        let distance_view = target.distance.create_view(&Default::default());
        let attachments = [
            Some(wgpu::RenderPassColorAttachment {
                view: &colour_view,
                depth_slice: None,
                resolve_target: None,
                ops: wgpu::Operations {
                    load: wgpu::LoadOp::Clear(background),
                    store: wgpu::StoreOp::Store,
                },
            }),
            Some(wgpu::RenderPassColorAttachment {
                view: &distance_view,
                depth_slice: None,
                resolve_target: None,
                ops: wgpu::Operations {
                    load: wgpu::LoadOp::Clear(wgpu::Color::TRANSPARENT),
                    store: wgpu::StoreOp::Store,
                },
            }),
        ];
        let mut encoder = self.device.create_command_encoder(&Default::default());
        {
            let mut pass = encoder.begin_render_pass(&wgpu::RenderPassDescriptor {
                label: Some("cameras"),
                color_attachments: &attachments[..if self.with_depth { 2 } else { 1 }],
                depth_stencil_attachment: Some(wgpu::RenderPassDepthStencilAttachment {
                    view: &target.depth,
                    depth_ops: Some(wgpu::Operations {
                        load: wgpu::LoadOp::Clear(1.0),
                        store: wgpu::StoreOp::Discard,
                    }),
                    stencil_ops: None,
                }),
                ..Default::default()
            });
            pass.set_pipeline(if self.with_depth {
                &self.depth_pipeline
            } else {
                &self.colour_pipeline
            });
            pass.set_vertex_buffer(0, self.vertices.slice(..));
            pass.set_index_buffer(self.index_buffer.slice(..), wgpu::IndexFormat::Uint32);
            for i in 0..views {
                pass.set_viewport(
                    0.0,
                    (i * height) as f32,
                    width as f32,
                    height as f32,
                    0.0,
                    1.0,
                );
                pass.set_scissor_rect(0, i * height, width, height);
                pass.set_bind_group(0, &self.bind_group, &[i * CAMERA_SLOT as u32]);
                pass.draw_indexed(0..self.index_count, 0, 0..1);
            }
        }
        let size = wgpu::Extent3d {
            width,
            height: height * views,
            depth_or_array_layers: 1,
        };
        let mut copies = vec![(&target.colour, &target.readback)];
        if self.with_depth {
            copies.push((&target.distance, &target.distance_readback));
        }
        for (texture, buffer) in copies {
            encoder.copy_texture_to_buffer(
                wgpu::TexelCopyTextureInfo {
                    texture,
                    mip_level: 0,
                    origin: wgpu::Origin3d::ZERO,
                    aspect: wgpu::TextureAspect::All,
                },
                wgpu::TexelCopyBufferInfo {
                    buffer,
                    layout: wgpu::TexelCopyBufferLayout {
                        offset: 0,
                        bytes_per_row: Some(target.padded_row),
                        rows_per_image: None,
                    },
                },
                size,
            );
        }
        self.queue.submit([encoder.finish()]);
        target
            .readback
            .slice(..)
            .map_async(wgpu::MapMode::Read, |_| {});
        if self.with_depth {
            target
                .distance_readback
                .slice(..)
                .map_async(wgpu::MapMode::Read, |_| {});
        }
    }

    fn read(
        &mut self,
        cameras: &[usize],
        width: u32,
        height: u32,
        with_depth: bool,
    ) -> Result<Vec<Image>, SimError> {
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| SimError::Render(format!("waiting for the GPU: {e}")))?;
        let target = &self.targets[&(width, height, cameras.len() as u32)];
        let data = target
            .readback
            .slice(..)
            .get_mapped_range()
            .map_err(|e| SimError::Render(format!("reading the image back: {e}")))?;
        let distances = if with_depth {
            Some(
                target
                    .distance_readback
                    .slice(..)
                    .get_mapped_range()
                    .map_err(|e| SimError::Render(format!("reading the depth back: {e}")))?,
            )
        } else {
            None
        };
        let images = cameras
            .iter()
            .enumerate()
            .map(|(i, &camera)| {
                let mut rgb = Vec::with_capacity((width * height * 3) as usize);
                for row in 0..height {
                    let start = ((i as u32 * height + row) * target.padded_row) as usize;
                    for px in data[start..start + (width * 4) as usize].chunks_exact(4) {
                        rgb.extend_from_slice(&px[..3]);
                    }
                }
                let depth = distances.as_ref().map(|d| {
                    let mut depth = Vec::with_capacity((width * height) as usize);
                    for row in 0..height {
                        let start = ((i as u32 * height + row) * target.padded_row) as usize;
                        depth.extend(
                            d[start..start + (width * 4) as usize]
                                .chunks_exact(4)
                                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])),
                        );
                    }
                    depth
                });
                Image {
                    camera: self.cameras[camera].name.clone(),
                    width,
                    height,
                    rgb,
                    depth,
                }
            })
            .collect();
        drop(data);
        target.readback.unmap();
        if let Some(d) = distances {
            drop(d);
            target.distance_readback.unmap();
        }
        Ok(images)
    }
}

/// A frame being rendered; pass it to [`Renderer::finish`].
#[must_use = "a started frame must be finished"]
pub struct PendingFrame {
    done: Vec<Image>,
    last: Vec<usize>,
    with_depth: bool,
    width: u32,
    height: u32,
    factor: u32,
}

/// Averages `f x f` blocks of colour; depth keeps each block's first sample.
fn downsample(image: Image, f: u32) -> Image {
    if f == 1 {
        return image;
    }
    let (w, h) = (image.width / f, image.height / f);
    let src_w = image.width as usize;
    let mut rgb = vec![0u8; (w * h * 3) as usize];
    for y in 0..h as usize {
        for x in 0..w as usize {
            for c in 0..3 {
                let mut sum = 0u32;
                for dy in 0..f as usize {
                    for dx in 0..f as usize {
                        sum += image.rgb
                            [((y * f as usize + dy) * src_w + x * f as usize + dx) * 3 + c]
                            as u32;
                    }
                }
                rgb[(y * w as usize + x) * 3 + c] = ((sum + f * f / 2) / (f * f)) as u8;
            }
        }
    }
    let depth = image.depth.map(|d| {
        (0..h as usize)
            .flat_map(|y| (0..w as usize).map(move |x| (y, x)))
            .map(|(y, x)| d[y * f as usize * src_w + x * f as usize])
            .collect()
    });
    Image {
        camera: image.camera,
        width: w,
        height: h,
        rgb,
        depth,
    }
}

impl Image {
    /// Writes the image as an RGB PNG.
    pub fn write_png(&self, path: &std::path::Path) -> Result<(), SimError> {
        let io = |e: String| SimError::Render(format!("writing {}: {e}", path.display()));
        let file = std::fs::File::create(path).map_err(|e| io(e.to_string()))?;
        let mut encoder = png::Encoder::new(std::io::BufWriter::new(file), self.width, self.height);
        encoder.set_color(png::ColorType::Rgb);
        encoder.set_depth(png::BitDepth::Eight);
        let mut writer = encoder.write_header().map_err(|e| io(e.to_string()))?;
        writer
            .write_image_data(&self.rgb)
            .map_err(|e| io(e.to_string()))
    }
}

/// The views side by side, in the order given, with a 2-pixel white gap.
pub fn contact_sheet(images: &[Image]) -> Image {
    let gap = 2;
    let height = images.iter().map(|i| i.height).max().unwrap_or(0);
    let width =
        images.iter().map(|i| i.width).sum::<u32>() + gap * images.len().saturating_sub(1) as u32;
    let mut rgb = vec![255u8; (width * height * 3) as usize];
    let mut x0 = 0;
    for image in images {
        for row in 0..image.height {
            let src = (row * image.width * 3) as usize;
            let dst = ((row * width + x0) * 3) as usize;
            rgb[dst..dst + (image.width * 3) as usize]
                .copy_from_slice(&image.rgb[src..src + (image.width * 3) as usize]);
        }
        x0 += image.width + gap;
    }
    let camera = images
        .iter()
        .map(|i| i.camera.as_str())
        .collect::<Vec<_>>()
        .join(" | ");
    Image {
        camera,
        width,
        height,
        rgb,
        depth: None,
    }
}

fn log_adapter_once(name: &str) {
    static LOGGED: std::sync::Once = std::sync::Once::new();
    LOGGED.call_once(|| eprintln!("clfd renderer: using adapter {name}"));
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
