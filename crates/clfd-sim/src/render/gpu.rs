//! The device, the scene's buffers and the pipeline: what [`Renderer::new`] sets up once.

use std::collections::HashMap;

use bytemuck::{Pod, Zeroable};

use super::mesh::{tessellate, SEGMENTS};
use crate::config::{CameraConfig, RenderConfig};
use crate::scene::{Lod, Scene};
use crate::{SimError, World};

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

pub(super) const CAMERA_SLOT: u64 = 256;
pub(super) const COLOR_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Rgba8Unorm;
pub(super) const DEPTH_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Depth32Float;
/// Linear view depth, written beside the colour so that every backend can read it back
/// (GL cannot copy depth textures).
pub(super) const DISTANCE_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::R32Float;

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct Vertex {
    position: [f32; 3],
    normal: [f32; 3],
    visual: u32,
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
pub(super) struct VisualUniform {
    pub(super) model: [[f32; 4]; 4],
    pub(super) colour: [f32; 4],
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
pub(super) struct CameraUniform {
    pub(super) view_proj: [[f32; 4]; 4],
    pub(super) light_direction: [f32; 4],
    /// ambient, light intensity, unused, unused
    pub(super) light: [f32; 4],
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

/// Renders a [`World`]'s cameras. Build once per world (it uploads the world's geometry).
pub struct Renderer {
    pub(super) device: wgpu::Device,
    pub(super) queue: wgpu::Queue,
    pub(super) colour_pipeline: wgpu::RenderPipeline,
    pub(super) depth_pipeline: wgpu::RenderPipeline,
    pub(super) bind_group: wgpu::BindGroup,
    pub(super) vertices: wgpu::Buffer,
    pub(super) index_buffer: wgpu::Buffer,
    pub(super) index_count: u32,
    pub(super) visual_buffer: wgpu::Buffer,
    pub(super) camera_buffer: wgpu::Buffer,
    pub(super) scene: Scene,
    /// The scene's cameras, then its random ones ([`crate::SceneConfig::all_cameras`]).
    pub(super) cameras: Vec<CameraConfig>,
    pub(super) random_cameras: crate::RandomCameras,
    /// The viewing directions the random cameras keep away from (unit, world).
    pub(super) held_out: Vec<rapier3d::glamx::Vec3>,
    pub(super) max_cameras: usize,
    pub(super) targets: HashMap<(u32, u32, u32), Target>,
    pub(super) adapter: String,
    pub(super) settings: RenderConfig,
    pub(super) with_depth: bool,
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
        let cameras = config.all_cameras();
        let max_cameras = cameras.len().max(1);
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
            cameras,
            random_cameras: config.random_cameras.clone(),
            held_out: config.random_cameras.held_out(&config.cameras),
            targets: HashMap::new(),
            adapter: adapter_name,
            settings: config.render.clone(),
            with_depth: false,
        })
    }

    /// Whether images also carry linear depth ([`crate::Image::depth`]); off by default.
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

    /// The names of the cameras, the random ones last.
    pub fn camera_names(&self) -> Vec<&str> {
        self.cameras.iter().map(|c| c.name.as_str()).collect()
    }
}

/// The stacked viewports of one (width, height, views): colour, distance and depth targets and
/// their readback buffers, made once and kept.
pub(super) struct Target {
    pub(super) colour: wgpu::Texture,
    pub(super) distance: wgpu::Texture,
    pub(super) depth: wgpu::TextureView,
    pub(super) readback: wgpu::Buffer,
    pub(super) distance_readback: wgpu::Buffer,
    /// Bytes per row of both readbacks (colour and distance are 4 bytes per pixel).
    pub(super) padded_row: u32,
}

impl Renderer {
    pub(super) fn target(&mut self, width: u32, height: u32, views: u32) -> &Target {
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
}

fn log_adapter_once(name: &str) {
    static LOGGED: std::sync::Once = std::sync::Once::new();
    LOGGED.call_once(|| eprintln!("clfd renderer: using adapter {name}"));
}
