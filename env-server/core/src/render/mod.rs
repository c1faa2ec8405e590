//! Headless wgpu renderer: the wrist camera's RGB and depth images and a third-person overview.
//!
//! [`GpuContext`] (`device`) owns what every environment shares: the device, the pipelines
//! (`pipelines`), and the five tissue meshes (tiled for frustum culling, [`mesh`]) with their
//! textures, uploaded once. [`EnvRenderer`] owns one environment's targets, readback buffers and
//! uniforms (`target`); per step only what moved is written (camera and probe; the tissue's pose
//! after a dynamic shift; new path points), and only the tiles in view are drawn (`cull`). At
//! each reset the target patch is rasterised in plan view into a mask (`mask`) that the tissue's
//! own pass paints green, so the overlay follows the surface exactly. Runs on any wgpu adapter: a
//! GPU when there is one, else Mesa's lavapipe (Vulkan on the CPU). No window, no display server.
//!
//! Behind the default cargo feature `render`; without it the core builds without wgpu and an
//! environment has no images.

mod cull;
mod device;
mod mask;
mod mesh;
mod pipelines;
mod target;

pub use crate::camera::OVERVIEW_SIZE;
pub use device::GpuContext;

use crate::camera::{CameraPose, DEPTH_RANGE, PinholeCamera};
use crate::error::EnvError;
use crate::image_io::RgbImage;
use crate::observation::WristImages;
use crate::region::TargetRegion;
use cull::visible_tiles;
use device::ObjectSlot;
use mask::{MASK_SIZE, mask_texture, rasterise_patch};
use mesh::GpuMesh;
use pipelines::{FAR, NEAR};
use rapier3d::glamx::Mat4;
// wgpu's clip space has depth in [0, 1], like Direct3D.
use rapier3d::glamx::glam::camera::rh::{proj::directx::perspective, view::look_at_mat4};
use rapier3d::math::{Pose3, Vec3};
use std::ops::Range;
use std::sync::Arc;
use target::Target;

const PROBE_GREY: [f32; 4] = [0.16, 0.16, 0.18, 1.0];
const DRAPE_BLUE: [f32; 4] = [0.16, 0.33, 0.62, 1.0];
const PATH_YELLOW: [f32; 4] = [1.0, 0.86, 0.0, 1.0];

/// One environment's view of the shared GPU: targets, uniforms, the episode's patch and path.
pub struct EnvRenderer {
    gpu: Arc<GpuContext>,
    camera: PinholeCamera,
    wrist: Target,
    overview: Target,
    tissue_index: usize,
    tissue_pose: Pose3,
    tissue_object: ObjectSlot,
    probe_object: ObjectSlot,
    table_object: ObjectSlot,
    path_object: ObjectSlot,
    mask: wgpu::Texture,
    mask_view: wgpu::TextureView,
    /// Mask placement: origin (xy) and 1 / extent (zw), tissue plan view.
    mask_placement: [f32; 4],
    path: wgpu::Buffer,
    path_capacity: u64,
    path_uploaded: usize,
}

impl EnvRenderer {
    /// Targets for an `image_size` x `image_size` wrist camera (and the overview).
    pub fn new(gpu: Arc<GpuContext>, camera: PinholeCamera, image_size: u32) -> Self {
        let wrist = Target::new(&gpu, "wrist", image_size, image_size);
        let overview = Target::new(&gpu, "overview", OVERVIEW_SIZE.0, OVERVIEW_SIZE.1);
        let tissue_object = gpu.object_slot("tissue object");
        let probe_object = gpu.object_slot("probe object");
        let table_object = gpu.object_slot("table object");
        let path_object = gpu.object_slot("path object");
        gpu.write_object(&table_object, Mat4::IDENTITY, DRAPE_BLUE, false, None);
        // The path is drawn 1 mm above the tip positions so it shows on the surface.
        gpu.write_object(&path_object, Mat4::from_translation(Vec3::new(0.0, 0.0, 0.001)), PATH_YELLOW, false, None);
        let mask = mask_texture(&gpu.device, "target mask", MASK_SIZE);
        let mask_view = mask.create_view(&Default::default());
        let path_capacity = 256;
        let path = path_buffer(&gpu, path_capacity);
        EnvRenderer {
            gpu,
            camera,
            wrist,
            overview,
            tissue_index: 0,
            tissue_pose: Pose3::IDENTITY,
            tissue_object,
            probe_object,
            table_object,
            path_object,
            mask,
            mask_view,
            mask_placement: [0.0; 4],
            path,
            path_capacity,
            path_uploaded: 0,
        }
    }

    /// New episode: the tissue, its pose and the target patch (its mask uploaded once here).
    pub fn begin_episode(&mut self, tissue_index: usize, pose: Pose3, region: &TargetRegion) {
        let gpu = &self.gpu;
        self.tissue_index = tissue_index;
        let (texels, placement) = rasterise_patch(region);
        gpu.queue.write_texture(
            self.mask.as_image_copy(),
            &texels,
            wgpu::TexelCopyBufferLayout { offset: 0, bytes_per_row: Some(MASK_SIZE as u32), rows_per_image: None },
            self.mask.size(),
        );
        self.mask_placement = placement;
        let texture = &gpu.tissues[tissue_index].texture;
        self.tissue_object.bind =
            gpu.object_bind("tissue object", &self.tissue_object.buffer, texture, &self.mask_view);
        self.path_uploaded = 0;
        self.set_tissue_pose(pose);
    }

    /// Moves the tissue (and its target) to `pose`.
    pub fn set_tissue_pose(&mut self, pose: Pose3) {
        self.tissue_pose = pose;
        self.gpu.write_object(&self.tissue_object, pose.to_mat4(), [1.0; 4], true, Some(self.mask_placement));
    }

    /// Renders the wrist camera with the tip at `tip`.
    pub fn wrist(&mut self, tip: Vec3, depth: bool) -> Result<WristImages, EnvError> {
        let pose = self.camera.pose(tip);
        let proj = perspective(self.camera.fov_deg.to_radians(), 1.0, NEAR, FAR);
        let view = look_at_mat4(pose.eye, pose.eye + pose.forward, pose.up);
        self.wrist.set_camera(&self.gpu, proj * view, &pose);
        self.gpu.write_object(&self.probe_object, Mat4::from_translation(tip), PROBE_GREY, false, None);
        let visible = visible_tiles(&self.camera, &pose, self.tissue_pose, &self.gpu.tissues[self.tissue_index].tiles);
        self.draw(&self.wrist, &visible, false);
        let (rgb, raw_depth) = self.wrist.read(&self.gpu, depth)?;
        let depth = raw_depth.map(|buffer| {
            buffer
                .into_iter()
                .map(|d| {
                    // Depth-buffer value (0 at NEAR, 1 at FAR) to distance along the optical axis.
                    let z = NEAR * FAR / (FAR - d * (FAR - NEAR));
                    if (DEPTH_RANGE.0..=DEPTH_RANGE.1).contains(&z) { z } else { 0.0 }
                })
                .collect()
        });
        Ok(WristImages { size: self.wrist.width, rgb, depth })
    }

    /// Renders the static third-person camera, with the probe at `tip` and `path` (world tip
    /// positions so far) drawn over the surface, `OVERVIEW_SIZE`.
    pub fn overview(&mut self, tip: Vec3, path: &[Vec3]) -> Result<RgbImage, EnvError> {
        let eye = Vec3::new(0.0, -0.22, 0.20);
        let target = Vec3::new(0.0, -0.01, 0.0);
        let forward = (target - eye).normalize();
        let right = forward.cross(Vec3::Z).normalize();
        let pose = CameraPose { eye, forward, right, up: right.cross(forward) };
        let aspect = OVERVIEW_SIZE.0 as f32 / OVERVIEW_SIZE.1 as f32;
        let proj = perspective(45f32.to_radians(), aspect, NEAR, FAR);
        self.overview.set_camera(&self.gpu, proj * look_at_mat4(eye, target, pose.up), &pose);
        self.gpu.write_object(&self.probe_object, Mat4::from_translation(tip), PROBE_GREY, false, None);
        self.upload_path(path);
        let all = 0..self.gpu.tissues[self.tissue_index].mesh.index_count;
        self.draw(&self.overview, std::slice::from_ref(&all), true);
        let data = self.overview.read(&self.gpu, false)?.0;
        Ok(RgbImage { width: OVERVIEW_SIZE.0, height: OVERVIEW_SIZE.1, data })
    }

    /// Appends the path points not yet on the GPU (the buffer grows by doubling).
    fn upload_path(&mut self, path: &[Vec3]) {
        if path.len() < self.path_uploaded {
            self.path_uploaded = 0;
        }
        if path.len() as u64 > self.path_capacity {
            self.path_capacity = (path.len() as u64).next_power_of_two();
            self.path = path_buffer(&self.gpu, self.path_capacity);
            self.path_uploaded = 0;
        }
        let new: Vec<[f32; 3]> = path[self.path_uploaded..].iter().map(|p| p.to_array()).collect();
        self.gpu.queue.write_buffer(&self.path, self.path_uploaded as u64 * 12, bytemuck::cast_slice(&new));
        self.path_uploaded = path.len();
    }

    fn draw(&self, target: &Target, tissue_ranges: &[Range<u32>], with_path: bool) {
        let gpu = &self.gpu;
        let mut encoder = gpu.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("frame") });
        {
            let clear = |view| {
                Some(wgpu::RenderPassColorAttachment {
                    view,
                    depth_slice: None,
                    resolve_target: None,
                    ops: wgpu::Operations {
                        load: wgpu::LoadOp::Clear(wgpu::Color::BLACK),
                        store: wgpu::StoreOp::Store,
                    },
                })
            };
            let mut pass = encoder.begin_render_pass(&wgpu::RenderPassDescriptor {
                label: Some("scene pass"),
                color_attachments: &[clear(&target.colour_view)],
                depth_stencil_attachment: Some(wgpu::RenderPassDepthStencilAttachment {
                    view: &target.depth_view,
                    depth_ops: Some(wgpu::Operations { load: wgpu::LoadOp::Clear(1.0), store: wgpu::StoreOp::Store }),
                    stencil_ops: None,
                }),
                timestamp_writes: None,
                occlusion_query_set: None,
                multiview_mask: None,
            });
            pass.set_bind_group(0, &target.camera_bind, &[]);
            pass.set_pipeline(&gpu.pipelines.surface);
            let tissue = &gpu.tissues[self.tissue_index].mesh;
            pass.set_bind_group(1, &self.tissue_object.bind, &[]);
            set_mesh(&mut pass, tissue);
            for r in tissue_ranges {
                pass.draw_indexed(r.clone(), 0, 0..1);
            }
            for (mesh, object) in [(&gpu.probe, &self.probe_object), (&gpu.table, &self.table_object)] {
                pass.set_bind_group(1, &object.bind, &[]);
                set_mesh(&mut pass, mesh);
                pass.draw_indexed(0..mesh.index_count, 0, 0..1);
            }
            if with_path && self.path_uploaded >= 2 {
                pass.set_pipeline(&gpu.pipelines.line);
                pass.set_bind_group(1, &self.path_object.bind, &[]);
                pass.set_vertex_buffer(0, self.path.slice(..));
                pass.draw(0..self.path_uploaded as u32, 0..1);
            }
        }
        let size = wgpu::Extent3d { width: target.width, height: target.height, depth_or_array_layers: 1 };
        let depth_copy =
            wgpu::TexelCopyTextureInfo { aspect: wgpu::TextureAspect::DepthOnly, ..target.depth.as_image_copy() };
        for (i, texture) in [target.colour.as_image_copy(), depth_copy].into_iter().enumerate() {
            encoder.copy_texture_to_buffer(
                texture,
                wgpu::TexelCopyBufferInfo {
                    buffer: &target.readback,
                    layout: wgpu::TexelCopyBufferLayout {
                        offset: (i as u32 * target.padded_row * target.height) as u64,
                        bytes_per_row: Some(target.padded_row),
                        rows_per_image: Some(target.height),
                    },
                },
                size,
            );
        }
        gpu.queue.submit([encoder.finish()]);
    }
}

/// lavapipe frees its per-frame memory and glibc hands it back to the kernel (madvise) each
/// frame, so every frame pays for page faults on fresh zeroed pages (a third of the step time
/// measured here). Keeping freed memory in the process removes that.
pub fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets allocator tunables; it is thread-safe in glibc.
    unsafe {
        libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30);
        libc::mallopt(libc::M_MMAP_THRESHOLD, 64 << 20);
    }
}

fn set_mesh<'a>(pass: &mut wgpu::RenderPass<'a>, mesh: &'a GpuMesh) {
    pass.set_vertex_buffer(0, mesh.vertices.slice(..));
    pass.set_index_buffer(mesh.indices.slice(..), wgpu::IndexFormat::Uint32);
}

fn path_buffer(gpu: &GpuContext, capacity: u64) -> wgpu::Buffer {
    gpu.device.create_buffer(&wgpu::BufferDescriptor {
        label: Some("probe path"),
        size: capacity * 12,
        usage: wgpu::BufferUsages::VERTEX | wgpu::BufferUsages::COPY_DST,
        mapped_at_creation: false,
    })
}
