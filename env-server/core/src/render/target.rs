//! One view's render targets (colour and depth), its camera uniform, and the readback: both
//! images copied into one buffer with rows padded to 256 bytes, mapped and unpadded.

use super::device::GpuContext;
use super::pipelines::{COLOUR_FORMAT, CameraUniform, DEPTH_FORMAT};
use crate::camera::CameraPose;
use crate::error::EnvError;
use rapier3d::glamx::Mat4;
use rapier3d::math::Vec3;

/// One view's render targets, readback buffer and camera uniform.
pub(super) struct Target {
    pub(super) width: u32,
    pub(super) height: u32,
    pub(super) colour: wgpu::Texture,
    pub(super) depth: wgpu::Texture,
    pub(super) colour_view: wgpu::TextureView,
    pub(super) depth_view: wgpu::TextureView,
    /// Bytes per row in the readback buffer, padded to 256.
    pub(super) padded_row: u32,
    pub(super) readback: wgpu::Buffer,
    pub(super) camera: wgpu::Buffer,
    pub(super) camera_bind: wgpu::BindGroup,
}

impl Target {
    pub(super) fn new(gpu: &GpuContext, label: &str, width: u32, height: u32) -> Self {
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
            layout: &gpu.pipelines.camera_layout,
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

    pub(super) fn set_camera(&self, gpu: &GpuContext, view_proj: Mat4, pose: &CameraPose) {
        let light = Vec3::new(-0.3, 0.4, 0.87);
        let u = CameraUniform {
            view_proj: view_proj.to_cols_array_2d(),
            eye: pose.eye.extend(1.0).to_array(),
            forward: pose.forward.extend(0.0).to_array(),
            light: light.extend(0.0).to_array(),
        };
        gpu.queue.write_buffer(&self.camera, 0, bytemuck::bytes_of(&u));
    }

    /// Maps the readback buffer and unpads it: RGB bytes and, if asked, depth-buffer values.
    pub(super) fn read(&self, gpu: &GpuContext, depth: bool) -> Result<(Vec<u8>, Option<Vec<f32>>), EnvError> {
        let slice = self.readback.slice(..);
        let (sender, receiver) = std::sync::mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = sender.send(r);
        });
        gpu.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| EnvError::Render(format!("GPU wait failed: {e}")))?;
        receiver
            .recv()
            .map_err(|_| EnvError::Render("readback was dropped".into()))?
            .map_err(|e| EnvError::Render(format!("readback failed: {e}")))?;
        let (w, h, row) = (self.width as usize, self.height as usize, self.padded_row as usize);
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
        self.readback.unmap();
        Ok(out)
    }
}
