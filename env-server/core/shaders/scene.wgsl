// TissueScan scene shader: lit, optionally textured surfaces and flat-coloured lines.
// Depth images come from the depth buffer, linearised on the host.

struct Camera {
    view_proj: mat4x4<f32>,
    eye: vec4<f32>,
    forward: vec4<f32>,
    light: vec4<f32>,
};

struct Object {
    model: mat4x4<f32>,
    colour: vec4<f32>,
    // x: 1 to use the texture, 0 for the flat colour; y: 1 to paint the target region.
    params: vec4<f32>,
    // Target mask placement in the object's plan view: origin (xy) and 1 / extent (zw).
    mask: vec4<f32>,
};

const TARGET_GREEN = vec3<f32>(0.10, 0.78, 0.22);

@group(0) @binding(0) var<uniform> camera: Camera;
@group(1) @binding(0) var<uniform> object: Object;
@group(1) @binding(1) var albedo: texture_2d<f32>;
@group(1) @binding(2) var albedo_sampler: sampler;
// The target region rasterised in plan view: painting it in the tissue's own pass makes the
// overlay follow the surface exactly, with no z-fighting and no change to depth.
@group(1) @binding(3) var target_mask: texture_2d<f32>;

struct SurfaceIn {
    @location(0) position: vec3<f32>,
    @location(1) normal: vec3<f32>,
    @location(2) uv: vec2<f32>,
};

struct SurfaceOut {
    @builtin(position) clip: vec4<f32>,
    @location(0) world: vec3<f32>,
    @location(1) normal: vec3<f32>,
    @location(2) uv: vec2<f32>,
    @location(3) plan: vec2<f32>,
};

@vertex
fn vs_surface(v: SurfaceIn) -> SurfaceOut {
    let world = (object.model * vec4<f32>(v.position, 1.0)).xyz;
    var out: SurfaceOut;
    out.clip = camera.view_proj * vec4<f32>(world, 1.0);
    out.world = world;
    out.normal = (object.model * vec4<f32>(v.normal, 0.0)).xyz;
    out.uv = v.uv;
    out.plan = v.position.xy;
    return out;
}

@fragment
fn fs_surface(in: SurfaceOut) -> @location(0) vec4<f32> {
    let texel = textureSample(albedo, albedo_sampler, in.uv).rgb;
    // Nearest mask texel (a fraction of a pixel on the surface): a load, cheaper than a filtered
    // sample on a software rasteriser.
    let mask_uv = (in.plan - object.mask.xy) * object.mask.zw;
    let mask_size = vec2<f32>(textureDimensions(target_mask));
    let in_mask = all(mask_uv >= vec2<f32>(0.0)) && all(mask_uv < vec2<f32>(1.0));
    let mask_texel = vec2<i32>(clamp(mask_uv * mask_size, vec2<f32>(0.0), mask_size - 1.0));
    let in_target = textureLoad(target_mask, mask_texel, 0).r * select(0.0, 1.0, in_mask) * object.params.y;
    let base = mix(mix(object.colour.rgb, texel, object.params.x), TARGET_GREEN, in_target);
    let n = normalize(in.normal);
    let to_eye = normalize(camera.eye.xyz - in.world);
    let key = max(dot(n, normalize(camera.light.xyz)), 0.0);
    let head = abs(dot(n, to_eye));
    let lit = base * (0.30 + 0.35 * key + 0.45 * head);
    return vec4<f32>(min(lit, vec3<f32>(1.0)), 1.0);
}

@vertex
fn vs_line(@location(0) position: vec3<f32>) -> @builtin(position) vec4<f32> {
    return camera.view_proj * object.model * vec4<f32>(position, 1.0);
}

@fragment
fn fs_line() -> @location(0) vec4<f32> {
    return object.colour;
}
