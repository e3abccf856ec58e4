//! Rendering a frame: the stacked viewports' targets, one render pass, one copy and one
//! readback per batch of views.

use super::camera::{mat, Look};
use super::gpu::{CameraUniform, VisualUniform, CAMERA_SLOT};
use super::image::{downsample, Image};
use super::Renderer;
use crate::{SimError, World};

/// Largest width or height accepted for one view.
pub const MAX_RESOLUTION: u32 = 4096;

impl Renderer {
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
