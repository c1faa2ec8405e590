//! Headless wgpu renderer: the wrist camera's RGB and depth images and a third-person overview.
//!
//! [`GpuContext`] owns what every environment shares: the device, the pipelines, and the five
//! tissue meshes (tiled for frustum culling) with their textures, uploaded once. [`EnvRenderer`]
//! owns one environment's targets, readback buffers and uniforms; per step only what moved is
//! written (camera and probe; the tissue's pose after a dynamic shift; new path points). At each
//! reset the target patch is rasterised in plan view into a mask that the tissue's own pass
//! paints green, so the overlay follows the surface exactly. Runs on any wgpu adapter: a GPU when there is one,
//! else Mesa's lavapipe (Vulkan on the CPU). No window, no display server.

use crate::camera::{CameraPose, DEPTH_RANGE, PinholeCamera};
use crate::error::EnvError;
use crate::region::TargetRegion;
use crate::scene::TABLE_HALF_SIDE;
use crate::tissue::{RenderLod, TissueLibrary};
use bytemuck::{Pod, Zeroable};
use rapier3d::glamx::Mat4;
// wgpu's clip space has depth in [0, 1], like Direct3D.
use rapier3d::glamx::glam::camera::rh::{proj::directx::perspective, view::look_at_mat4};
use rapier3d::math::{Pose3, Vec3};
use std::ops::Range;
use std::sync::Arc;
use wgpu::util::DeviceExt;

const COLOUR_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Rgba8Unorm;
/// Read back and linearised into the depth image (Vulkan can copy it; GL cannot).
const DEPTH_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Depth32Float;
const NEAR: f32 = 0.01;
const FAR: f32 = 3.0;
/// The tissue mesh is cut into `TILE_GRID` x `TILE_GRID` plan-view tiles for culling.
const TILE_GRID: usize = 16;
/// Overview image size (width, height).
pub const OVERVIEW_SIZE: (u32, u32) = (320, 240);
/// Side of the target mask texture (texels); over a region of at most 10 cm, < 0.2 mm each.
const MASK_SIZE: usize = 512;
const PROBE_GREY: [f32; 4] = [0.16, 0.16, 0.18, 1.0];
const DRAPE_BLUE: [f32; 4] = [0.16, 0.33, 0.62, 1.0];
const PATH_YELLOW: [f32; 4] = [1.0, 0.86, 0.0, 1.0];

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct Vertex {
    position: [f32; 3],
    normal: [f32; 3],
    uv: [f32; 2],
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct CameraUniform {
    view_proj: [[f32; 4]; 4],
    eye: [f32; 4],
    forward: [f32; 4],
    light: [f32; 4],
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct ObjectUniform {
    model: [[f32; 4]; 4],
    colour: [f32; 4],
    params: [f32; 4],
    mask: [f32; 4],
}

struct GpuMesh {
    vertices: wgpu::Buffer,
    indices: wgpu::Buffer,
    index_count: u32,
}

struct Tile {
    lo: Vec3,
    hi: Vec3,
    indices: Range<u32>,
}

struct GpuTissue {
    mesh: GpuMesh,
    texture: wgpu::TextureView,
    tiles: Vec<Tile>,
}

/// Device, pipelines and static meshes shared by every environment of a process.
pub struct GpuContext {
    device: wgpu::Device,
    queue: wgpu::Queue,
    adapter: wgpu::AdapterInfo,
    surface_pipeline: wgpu::RenderPipeline,
    line_pipeline: wgpu::RenderPipeline,
    camera_layout: wgpu::BindGroupLayout,
    object_layout: wgpu::BindGroupLayout,
    sampler: wgpu::Sampler,
    white: wgpu::TextureView,
    no_mask: wgpu::TextureView,
    tissues: Vec<GpuTissue>,
    probe: GpuMesh,
    table: GpuMesh,
}

impl GpuContext {
    /// Opens an adapter and uploads the tissues. `backend` is a wgpu backend list such as
    /// `"vulkan"` or `"gl"`; `None` reads `WGPU_BACKEND`, else tries all. With no adapter the
    /// error names the package that provides a CPU one.
    pub fn new(library: &TissueLibrary, backend: Option<&str>) -> Result<Arc<Self>, EnvError> {
        keep_freed_memory();
        let mut desc = wgpu::InstanceDescriptor::new_without_display_handle_from_env();
        if let Some(list) = backend {
            desc.backends = wgpu::Backends::from_comma_list(list);
        }
        let instance = wgpu::Instance::new(desc);
        let adapter = pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions {
            power_preference: wgpu::PowerPreference::HighPerformance,
            ..Default::default()
        }))
        .map_err(|e| {
            EnvError::Render(format!(
                "no graphics adapter ({e}); on a machine without a GPU install Mesa's lavapipe: `apt-get install mesa-vulkan-drivers`"
            ))
        })?;
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("tissuescan device"),
            required_limits: wgpu::Limits::downlevel_defaults().using_resolution(adapter.limits()),
            ..Default::default()
        }))
        .map_err(|e| EnvError::Render(format!("could not open {}: {e}", adapter.get_info().name)))?;

        let shader = device.create_shader_module(wgpu::include_wgsl!("../shaders/scene.wgsl"));
        let uniform_entry = |binding| wgpu::BindGroupLayoutEntry {
            binding,
            visibility: wgpu::ShaderStages::VERTEX_FRAGMENT,
            ty: wgpu::BindingType::Buffer { ty: wgpu::BufferBindingType::Uniform, has_dynamic_offset: false, min_binding_size: None },
            count: None,
        };
        let camera_layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("camera layout"),
            entries: &[uniform_entry(0)],
        });
        let object_layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("object layout"),
            entries: &[
                uniform_entry(0),
                wgpu::BindGroupLayoutEntry {
                    binding: 1,
                    visibility: wgpu::ShaderStages::FRAGMENT,
                    ty: wgpu::BindingType::Texture {
                        sample_type: wgpu::TextureSampleType::Float { filterable: true },
                        view_dimension: wgpu::TextureViewDimension::D2,
                        multisampled: false,
                    },
                    count: None,
                },
                wgpu::BindGroupLayoutEntry {
                    binding: 2,
                    visibility: wgpu::ShaderStages::FRAGMENT,
                    ty: wgpu::BindingType::Sampler(wgpu::SamplerBindingType::Filtering),
                    count: None,
                },
                wgpu::BindGroupLayoutEntry {
                    binding: 3,
                    visibility: wgpu::ShaderStages::FRAGMENT,
                    ty: wgpu::BindingType::Texture {
                        sample_type: wgpu::TextureSampleType::Float { filterable: true },
                        view_dimension: wgpu::TextureViewDimension::D2,
                        multisampled: false,
                    },
                    count: None,
                },
            ],
        });
        let layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("scene pipeline layout"),
            bind_group_layouts: &[Some(&camera_layout), Some(&object_layout)],
            immediate_size: 0,
        });
        let targets = [Some(wgpu::ColorTargetState { format: COLOUR_FORMAT, blend: None, write_mask: wgpu::ColorWrites::ALL })];
        let vertex_attributes = wgpu::vertex_attr_array![0 => Float32x3, 1 => Float32x3, 2 => Float32x2];
        let surface_buffers = [Some(wgpu::VertexBufferLayout {
            array_stride: std::mem::size_of::<Vertex>() as u64,
            step_mode: wgpu::VertexStepMode::Vertex,
            attributes: &vertex_attributes,
        })];
        let line_attributes = wgpu::vertex_attr_array![0 => Float32x3];
        let line_buffers = [Some(wgpu::VertexBufferLayout {
            array_stride: 12,
            step_mode: wgpu::VertexStepMode::Vertex,
            attributes: &line_attributes,
        })];
        let pipeline = |label, vs, fs, buffers: &[Option<wgpu::VertexBufferLayout>], topology, compare| {
            device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
                label: Some(label),
                layout: Some(&layout),
                vertex: wgpu::VertexState { module: &shader, entry_point: Some(vs), compilation_options: Default::default(), buffers },
                primitive: wgpu::PrimitiveState { topology, cull_mode: None, ..Default::default() },
                depth_stencil: Some(wgpu::DepthStencilState {
                    format: DEPTH_FORMAT,
                    depth_write_enabled: Some(true),
                    depth_compare: Some(compare),
                    stencil: Default::default(),
                    bias: Default::default(),
                }),
                multisample: Default::default(),
                fragment: Some(wgpu::FragmentState {
                    module: &shader,
                    entry_point: Some(fs),
                    compilation_options: Default::default(),
                    targets: &targets,
                }),
                multiview_mask: None,
                cache: None,
            })
        };
        let tri = wgpu::PrimitiveTopology::TriangleList;
        let surface_pipeline = pipeline("surface pipeline", "vs_surface", "fs_surface", &surface_buffers, tri, wgpu::CompareFunction::Less);
        let line_pipeline =
            pipeline("path pipeline", "vs_line", "fs_line", &line_buffers, wgpu::PrimitiveTopology::LineStrip, wgpu::CompareFunction::Always);

        let sampler = device.create_sampler(&wgpu::SamplerDescriptor {
            label: Some("albedo sampler"),
            address_mode_u: wgpu::AddressMode::ClampToEdge,
            address_mode_v: wgpu::AddressMode::ClampToEdge,
            mag_filter: wgpu::FilterMode::Linear,
            min_filter: wgpu::FilterMode::Linear,
            ..Default::default()
        });
        let white = upload_texture(&device, &queue, "white texture", 1, &[255, 255, 255]);
        let no_mask = mask_texture(&device, "empty mask", 1).create_view(&Default::default());
        let tissues = (0..crate::TISSUE_NAMES.len())
            .map(|i| {
                let m = &library.by_index(i).mesh;
                let (vertices, indices, tiles) = tiled_tissue(&m.render_lod);
                GpuTissue {
                    mesh: upload_mesh(&device, &m.name, &vertices, &indices),
                    texture: upload_texture(&device, &queue, &m.name, m.texture_size, &m.texture),
                    tiles,
                }
            })
            .collect();
        let (pv, pi) = probe_vertices();
        let probe = upload_mesh(&device, "probe", &pv, &pi);
        let (tv, ti) = table_mesh();
        let table = upload_mesh(&device, "table", &tv, &ti);
        Ok(Arc::new(GpuContext {
            adapter: adapter.get_info(),
            device,
            queue,
            surface_pipeline,
            line_pipeline,
            camera_layout,
            object_layout,
            sampler,
            white,
            no_mask,
            tissues,
            probe,
            table,
        }))
    }

    /// The adapter in use (name, backend, device type).
    pub fn adapter(&self) -> &wgpu::AdapterInfo {
        &self.adapter
    }

    fn object_slot(&self, label: &str) -> ObjectSlot {
        let buffer = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size: std::mem::size_of::<ObjectUniform>() as u64,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let bind = self.object_bind(label, &buffer, &self.white, &self.no_mask);
        ObjectSlot { buffer, bind }
    }

    fn object_bind(&self, label: &str, buffer: &wgpu::Buffer, texture: &wgpu::TextureView, mask: &wgpu::TextureView) -> wgpu::BindGroup {
        self.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some(label),
            layout: &self.object_layout,
            entries: &[
                wgpu::BindGroupEntry { binding: 0, resource: buffer.as_entire_binding() },
                wgpu::BindGroupEntry { binding: 1, resource: wgpu::BindingResource::TextureView(texture) },
                wgpu::BindGroupEntry { binding: 2, resource: wgpu::BindingResource::Sampler(&self.sampler) },
                wgpu::BindGroupEntry { binding: 3, resource: wgpu::BindingResource::TextureView(mask) },
            ],
        })
    }

    /// Writes an object's uniform; `mask` places the target mask (origin, 1 / extent) if painted.
    fn write_object(&self, slot: &ObjectSlot, model: Mat4, colour: [f32; 4], textured: bool, mask: Option<[f32; 4]>) {
        let params = [textured as u8 as f32, mask.is_some() as u8 as f32, 0.0, 0.0];
        let u = ObjectUniform { model: model.to_cols_array_2d(), colour, params, mask: mask.unwrap_or_default() };
        self.queue.write_buffer(&slot.buffer, 0, bytemuck::bytes_of(&u));
    }
}

struct ObjectSlot {
    buffer: wgpu::Buffer,
    bind: wgpu::BindGroup,
}

/// One view's render targets, readback buffer and camera uniform.
struct Target {
    width: u32,
    height: u32,
    colour: wgpu::Texture,
    depth: wgpu::Texture,
    colour_view: wgpu::TextureView,
    depth_view: wgpu::TextureView,
    /// Bytes per row in the readback buffer, padded to 256.
    padded_row: u32,
    readback: wgpu::Buffer,
    camera: wgpu::Buffer,
    camera_bind: wgpu::BindGroup,
}

impl Target {
    fn new(gpu: &GpuContext, label: &str, width: u32, height: u32) -> Self {
        let texture = |format, usage, suffix: &str| {
            gpu.device.create_texture(&wgpu::TextureDescriptor {
                label: Some(&format!("{label} {suffix}")),
                size: wgpu::Extent3d { width, height, depth_or_array_layers: 1 },
                mip_level_count: 1,
                sample_count: 1,
                dimension: wgpu::TextureDimension::D2,
                format,
                usage,
                view_formats: &[],
            })
        };
        let copyable = wgpu::TextureUsages::RENDER_ATTACHMENT | wgpu::TextureUsages::COPY_SRC;
        let colour = texture(COLOUR_FORMAT, copyable, "colour");
        let depth = texture(DEPTH_FORMAT, copyable, "depth buffer");
        // Both formats are 4 bytes per texel: one padded row layout serves both images.
        let padded_row = (4 * width).div_ceil(wgpu::COPY_BYTES_PER_ROW_ALIGNMENT) * wgpu::COPY_BYTES_PER_ROW_ALIGNMENT;
        let readback = gpu.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(&format!("{label} readback")),
            size: 2 * (padded_row * height) as u64,
            usage: wgpu::BufferUsages::COPY_DST | wgpu::BufferUsages::MAP_READ,
            mapped_at_creation: false,
        });
        let camera = gpu.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(&format!("{label} camera")),
            size: std::mem::size_of::<CameraUniform>() as u64,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let camera_bind = gpu.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some(&format!("{label} camera bind group")),
            layout: &gpu.camera_layout,
            entries: &[wgpu::BindGroupEntry { binding: 0, resource: camera.as_entire_binding() }],
        });
        Target {
            width,
            height,
            colour_view: colour.create_view(&Default::default()),
            depth_view: depth.create_view(&Default::default()),
            colour,
            depth,
            padded_row,
            readback,
            camera,
            camera_bind,
        }
    }

    fn set_camera(&self, gpu: &GpuContext, view_proj: Mat4, pose: &CameraPose) {
        let light = Vec3::new(-0.3, 0.4, 0.87);
        let u = CameraUniform {
            view_proj: view_proj.to_cols_array_2d(),
            eye: pose.eye.extend(1.0).to_array(),
            forward: pose.forward.extend(0.0).to_array(),
            light: light.extend(0.0).to_array(),
        };
        gpu.queue.write_buffer(&self.camera, 0, bytemuck::bytes_of(&u));
    }
}

/// Wrist camera images of one step.
#[derive(Clone, Debug, PartialEq)]
pub struct WristImages {
    /// Image side (pixels).
    pub size: u32,
    /// RGB, row-major, `size * size * 3` bytes, top row first.
    pub rgb: Vec<u8>,
    /// Depth along the optical axis in metres, `size * size`; 0 where there is no surface or
    /// outside the sensor's 7-30 cm. `None` when depth is off.
    pub depth: Option<Vec<f32>>,
}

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
        self.tissue_object.bind = gpu.object_bind("tissue object", &self.tissue_object.buffer, texture, &self.mask_view);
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
        let visible = self.visible_tiles(&pose);
        self.draw(&self.wrist, &visible, false);
        let (rgb, raw_depth) = self.read(&self.wrist, depth)?;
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
    /// positions so far) drawn over the surface. Returns RGB, `OVERVIEW_SIZE`.
    pub fn overview(&mut self, tip: Vec3, path: &[Vec3]) -> Result<Vec<u8>, EnvError> {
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
        Ok(self.read(&self.overview, false)?.0)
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

    /// Index ranges of the tissue tiles inside the wrist camera's frustum, adjacent ones merged.
    fn visible_tiles(&self, pose: &CameraPose) -> Vec<Range<u32>> {
        let t = self.camera.tan_half_fov();
        // Inward plane normals through the eye (sides), then near and far.
        let sides = [
            pose.forward * t - pose.right,
            pose.forward * t + pose.right,
            pose.forward * t - pose.up,
            pose.forward * t + pose.up,
        ];
        let inverse = self.tissue_pose.inverse();
        let eye = inverse.transform_point(pose.eye);
        let planes: Vec<(Vec3, f32)> = sides
            .iter()
            .map(|n| (*n, 0.0))
            .chain([(pose.forward, NEAR), (-pose.forward, -FAR)])
            .map(|(n, offset)| {
                let n = inverse.transform_vector(n);
                (n, n.dot(eye) + offset)
            })
            .collect();
        let mut ranges: Vec<Range<u32>> = Vec::new();
        for tile in &self.gpu.tissues[self.tissue_index].tiles {
            // Outside if the box corner farthest along a plane's normal is behind it.
            let inside = planes.iter().all(|(n, d)| {
                let corner = Vec3::select(n.cmpge(Vec3::ZERO), tile.hi, tile.lo);
                n.dot(corner) >= *d
            });
            if inside {
                match ranges.last_mut() {
                    Some(last) if last.end == tile.indices.start => last.end = tile.indices.end,
                    _ => ranges.push(tile.indices.clone()),
                }
            }
        }
        ranges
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
                    ops: wgpu::Operations { load: wgpu::LoadOp::Clear(wgpu::Color::BLACK), store: wgpu::StoreOp::Store },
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
            pass.set_pipeline(&gpu.surface_pipeline);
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
                pass.set_pipeline(&gpu.line_pipeline);
                pass.set_bind_group(1, &self.path_object.bind, &[]);
                pass.set_vertex_buffer(0, self.path.slice(..));
                pass.draw(0..self.path_uploaded as u32, 0..1);
            }
        }
        let size = wgpu::Extent3d { width: target.width, height: target.height, depth_or_array_layers: 1 };
        let depth_copy = wgpu::TexelCopyTextureInfo { aspect: wgpu::TextureAspect::DepthOnly, ..target.depth.as_image_copy() };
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

    /// Maps the readback buffer and unpads it: RGB bytes and, if asked, depth-buffer values.
    fn read(&self, target: &Target, depth: bool) -> Result<(Vec<u8>, Option<Vec<f32>>), EnvError> {
        let gpu = &self.gpu;
        let slice = target.readback.slice(..);
        let (sender, receiver) = std::sync::mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = sender.send(r);
        });
        gpu.device.poll(wgpu::PollType::wait_indefinitely()).map_err(|e| EnvError::Render(format!("GPU wait failed: {e}")))?;
        receiver
            .recv()
            .map_err(|_| EnvError::Render("readback was dropped".into()))?
            .map_err(|e| EnvError::Render(format!("readback failed: {e}")))?;
        let (w, h, row) = (target.width as usize, target.height as usize, target.padded_row as usize);
        let out = {
            let data = slice.get_mapped_range().map_err(|e| EnvError::Render(format!("readback map: {e:?}")))?;
            let mut rgb = vec![0u8; w * h * 3];
            for (y, out_row) in rgb.chunks_exact_mut(3 * w).enumerate() {
                for (px, out) in data[y * row..y * row + 4 * w].chunks_exact(4).zip(out_row.chunks_exact_mut(3)) {
                    out.copy_from_slice(&px[..3]);
                }
            }
            let depth = depth.then(|| {
                let mut values = vec![0f32; w * h];
                let base = row * h;
                for (y, out_row) in values.chunks_exact_mut(w).enumerate() {
                    let bytes = &data[base + y * row..base + y * row + 4 * w];
                    for (v, b) in out_row.iter_mut().zip(bytes.chunks_exact(4)) {
                        *v = f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
                    }
                }
                values
            });
            (rgb, depth)
        };
        target.readback.unmap();
        Ok(out)
    }
}

/// lavapipe frees its per-frame memory and glibc hands it back to the kernel (madvise) each
/// frame, so every frame pays for page faults on fresh zeroed pages (a third of the step time
/// measured here). Keeping freed memory in the process removes that.
fn keep_freed_memory() {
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

fn upload_mesh(device: &wgpu::Device, label: &str, vertices: &[Vertex], indices: &[u32]) -> GpuMesh {
    let vertices = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
        label: Some(&format!("{label} vertices")),
        contents: bytemuck::cast_slice(vertices),
        usage: wgpu::BufferUsages::VERTEX,
    });
    let index_buffer = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
        label: Some(&format!("{label} indices")),
        contents: bytemuck::cast_slice(indices),
        usage: wgpu::BufferUsages::INDEX,
    });
    GpuMesh { vertices, indices: index_buffer, index_count: indices.len() as u32 }
}

fn upload_texture(device: &wgpu::Device, queue: &wgpu::Queue, label: &str, size: usize, rgb: &[u8]) -> wgpu::TextureView {
    let rgba: Vec<u8> = rgb.chunks_exact(3).flat_map(|c| [c[0], c[1], c[2], 255]).collect();
    let texture = device.create_texture_with_data(
        queue,
        &wgpu::TextureDescriptor {
            label: Some(&format!("{label} texture")),
            size: wgpu::Extent3d { width: size as u32, height: size as u32, depth_or_array_layers: 1 },
            mip_level_count: 1,
            sample_count: 1,
            dimension: wgpu::TextureDimension::D2,
            format: wgpu::TextureFormat::Rgba8Unorm,
            usage: wgpu::TextureUsages::TEXTURE_BINDING,
            view_formats: &[],
        },
        wgpu::util::TextureDataOrder::LayerMajor,
        &rgba,
    );
    texture.create_view(&Default::default())
}

fn mask_texture(device: &wgpu::Device, label: &str, size: usize) -> wgpu::Texture {
    device.create_texture(&wgpu::TextureDescriptor {
        label: Some(label),
        size: wgpu::Extent3d { width: size as u32, height: size as u32, depth_or_array_layers: 1 },
        mip_level_count: 1,
        sample_count: 1,
        dimension: wgpu::TextureDimension::D2,
        format: wgpu::TextureFormat::R8Unorm,
        usage: wgpu::TextureUsages::TEXTURE_BINDING | wgpu::TextureUsages::COPY_DST,
        view_formats: &[],
    })
}

/// The patch triangles rasterised in plan view into a `MASK_SIZE`^2 coverage mask (texel
/// centres inside a triangle are 255), and the mask's placement (origin, 1 / extent).
fn rasterise_patch(region: &TargetRegion) -> (Vec<u8>, [f32; 4]) {
    let (lo, hi) = crate::geom2d::bounds(&region.outline_xy);
    // Square extent with a two-texel margin so the outline never touches the mask's edge.
    let extent = (hi[0] - lo[0]).max(hi[1] - lo[1]) * (1.0 + 4.0 / MASK_SIZE as f64);
    let centre = [(lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0];
    let origin = [centre[0] - extent / 2.0, centre[1] - extent / 2.0];
    let texel = extent / MASK_SIZE as f64;
    let mut mask = vec![0u8; MASK_SIZE * MASK_SIZE];
    let to_texel = |p: Vec3| [(p.x as f64 - origin[0]) / texel - 0.5, (p.y as f64 - origin[1]) / texel - 0.5];
    for t in &region.patch_triangles {
        let [a, b, c] = t.map(|i| to_texel(region.patch_vertices[i as usize]));
        let edge = |p: [f64; 2], q: [f64; 2], r: [f64; 2]| (q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0]);
        let area = edge(a, b, c);
        let clamp = |v: f64| (v.max(0.0) as usize).min(MASK_SIZE - 1);
        let (x0, x1) = (clamp(a[0].min(b[0]).min(c[0]).floor()), clamp(a[0].max(b[0]).max(c[0]).ceil()));
        let (y0, y1) = (clamp(a[1].min(b[1]).min(c[1]).floor()), clamp(a[1].max(b[1]).max(c[1]).ceil()));
        for y in y0..=y1 {
            for x in x0..=x1 {
                let p = [x as f64, y as f64];
                let (w0, w1, w2) = (edge(b, c, p), edge(c, a, p), edge(a, b, p));
                if [w0, w1, w2].iter().all(|w| w * area >= 0.0) {
                    mask[y * MASK_SIZE + x] = 255;
                }
            }
        }
    }
    (mask, [origin[0] as f32, origin[1] as f32, (1.0 / extent) as f32, (1.0 / extent) as f32])
}

/// Area-weighted vertex normals of a triangle mesh.
fn vertex_normals(positions: &[[f32; 3]], triangles: &[[u32; 3]]) -> Vec<Vec3> {
    let mut normals = vec![Vec3::ZERO; positions.len()];
    for t in triangles {
        let [a, b, c] = t.map(|i| Vec3::from_array(positions[i as usize]));
        let n = (b - a).cross(c - a);
        for i in t {
            normals[*i as usize] += n;
        }
    }
    normals.into_iter().map(|n| n.normalize_or(Vec3::Z)).collect()
}

/// The tissue's vertices and its triangles sorted into plan-view tiles, with each tile's box.
fn tiled_tissue(mesh: &RenderLod) -> (Vec<Vertex>, Vec<u32>, Vec<Tile>) {
    let normals = vertex_normals(&mesh.positions, &mesh.triangles);
    let vertices = mesh
        .positions
        .iter()
        .zip(&normals)
        .zip(&mesh.uvs)
        .map(|((p, n), uv)| Vertex { position: *p, normal: n.to_array(), uv: *uv })
        .collect();
    let (lo, hi) = mesh.positions.iter().fold(([f32::INFINITY; 2], [f32::NEG_INFINITY; 2]), |(lo, hi), p| {
        ([lo[0].min(p[0]), lo[1].min(p[1])], [hi[0].max(p[0]), hi[1].max(p[1])])
    });
    let cell = |v: f32, lo: f32, hi: f32| (((v - lo) / (hi - lo) * TILE_GRID as f32) as usize).min(TILE_GRID - 1);
    let mut buckets: Vec<Vec<[u32; 3]>> = vec![Vec::new(); TILE_GRID * TILE_GRID];
    for t in &mesh.triangles {
        let c = t.iter().fold(Vec3::ZERO, |acc, i| acc + Vec3::from_array(mesh.positions[*i as usize])) / 3.0;
        buckets[cell(c.y, lo[1], hi[1]) * TILE_GRID + cell(c.x, lo[0], hi[0])].push(*t);
    }
    let mut indices = Vec::with_capacity(mesh.triangles.len() * 3);
    let mut tiles = Vec::new();
    for bucket in buckets.into_iter().filter(|b| !b.is_empty()) {
        let start = indices.len() as u32;
        let (mut tlo, mut thi) = (Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY));
        for t in &bucket {
            for i in t {
                let p = Vec3::from_array(mesh.positions[*i as usize]);
                (tlo, thi) = (tlo.min(p), thi.max(p));
            }
            indices.extend_from_slice(t);
        }
        tiles.push(Tile { lo: tlo, hi: thi, indices: start..indices.len() as u32 });
    }
    (vertices, indices, tiles)
}

/// The probe's triangle mesh (shared with its collider) as vertices.
fn probe_vertices() -> (Vec<Vertex>, Vec<u32>) {
    let (positions, normals, triangles) = crate::scene::probe_mesh();
    let vertices = positions.iter().zip(&normals).map(|(p, n)| Vertex { position: p.to_array(), normal: n.to_array(), uv: [0.0; 2] }).collect();
    (vertices, triangles.into_iter().flatten().collect())
}

/// The drape-covered table: a square at z = 0.
fn table_mesh() -> (Vec<Vertex>, Vec<u32>) {
    let s = TABLE_HALF_SIDE;
    let v = [[-s, -s], [s, -s], [s, s], [-s, s]]
        .map(|[x, y]| Vertex { position: [x, y, 0.0], normal: [0.0, 0.0, 1.0], uv: [0.0; 2] })
        .to_vec();
    (v, vec![0, 1, 2, 0, 2, 3])
}
