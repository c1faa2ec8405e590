//! The device and what every environment shares: [`GpuContext`] opens an adapter, builds the
//! pipelines and uploads the five tissue meshes (tiled for culling), their textures, the probe and
//! the table once per process.

use super::mask::mask_texture;
use super::mesh::{GpuMesh, Tile, probe_vertices, table_mesh, tiled_tissue, upload_mesh, upload_texture};
use super::pipelines::{ObjectUniform, Pipelines};
use crate::error::EnvError;
use crate::tissue::{TISSUE_NAMES, TissueLibrary};
use rapier3d::glamx::Mat4;
use std::sync::Arc;

pub(super) struct GpuTissue {
    pub(super) mesh: GpuMesh,
    pub(super) texture: wgpu::TextureView,
    pub(super) tiles: Vec<Tile>,
}

/// Device, pipelines and static meshes shared by every environment of a process.
pub struct GpuContext {
    pub(super) device: wgpu::Device,
    pub(super) queue: wgpu::Queue,
    adapter: wgpu::AdapterInfo,
    pub(super) pipelines: Pipelines,
    pub(super) sampler: wgpu::Sampler,
    pub(super) white: wgpu::TextureView,
    pub(super) no_mask: wgpu::TextureView,
    pub(super) tissues: Vec<GpuTissue>,
    pub(super) probe: GpuMesh,
    pub(super) table: GpuMesh,
}

impl GpuContext {
    /// Opens an adapter and uploads the tissues. `backend` is a wgpu backend list such as
    /// `"vulkan"` or `"gl"`; `None` reads `WGPU_BACKEND`, else tries all. With no adapter the
    /// error names the package that provides a CPU one.
    pub fn new(library: &TissueLibrary, backend: Option<&str>) -> Result<Arc<Self>, EnvError> {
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

        let pipelines = Pipelines::new(&device);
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
        let tissues = (0..TISSUE_NAMES.len())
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
            pipelines,
            sampler,
            white,
            no_mask,
            tissues,
            probe,
            table,
        }))
    }

    /// One device per core (at most four), for sessions spread over them round-robin: a device
    /// has one queue, and on lavapipe (Vulkan on the CPU) a second device lets two sessions
    /// render at once (measured: 2 sessions 1.0x one session's throughput with one device, 1.24x
    /// with two).
    pub fn per_core(library: &TissueLibrary, backend: Option<&str>) -> Result<Vec<Arc<Self>>, EnvError> {
        let n = std::thread::available_parallelism().map_or(1, |n| n.get()).clamp(1, 4);
        (0..n).map(|_| GpuContext::new(library, backend)).collect()
    }

    /// The adapter in use (name, backend, device type).
    pub fn adapter(&self) -> &wgpu::AdapterInfo {
        &self.adapter
    }

    pub(super) fn object_slot(&self, label: &str) -> ObjectSlot {
        let buffer = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size: std::mem::size_of::<ObjectUniform>() as u64,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let bind = self.object_bind(label, &buffer, &self.white, &self.no_mask);
        ObjectSlot { buffer, bind }
    }

    pub(super) fn object_bind(
        &self,
        label: &str,
        buffer: &wgpu::Buffer,
        texture: &wgpu::TextureView,
        mask: &wgpu::TextureView,
    ) -> wgpu::BindGroup {
        self.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some(label),
            layout: &self.pipelines.object_layout,
            entries: &[
                wgpu::BindGroupEntry { binding: 0, resource: buffer.as_entire_binding() },
                wgpu::BindGroupEntry { binding: 1, resource: wgpu::BindingResource::TextureView(texture) },
                wgpu::BindGroupEntry { binding: 2, resource: wgpu::BindingResource::Sampler(&self.sampler) },
                wgpu::BindGroupEntry { binding: 3, resource: wgpu::BindingResource::TextureView(mask) },
            ],
        })
    }

    /// Writes an object's uniform; `mask` places the target mask (origin, 1 / extent) if painted.
    pub(super) fn write_object(
        &self,
        slot: &ObjectSlot,
        model: Mat4,
        colour: [f32; 4],
        textured: bool,
        mask: Option<[f32; 4]>,
    ) {
        let params = [textured as u8 as f32, mask.is_some() as u8 as f32, 0.0, 0.0];
        let u = ObjectUniform { model: model.to_cols_array_2d(), colour, params, mask: mask.unwrap_or_default() };
        self.queue.write_buffer(&slot.buffer, 0, bytemuck::bytes_of(&u));
    }
}

pub(super) struct ObjectSlot {
    pub(super) buffer: wgpu::Buffer,
    pub(super) bind: wgpu::BindGroup,
}
