//! The one boundary between the wire (`tissuescan.v1` protobuf types) and the domain types of
//! the simulation core, both directions, and the one table from domain errors to status codes.
//! The server converts requests to domain values and answers back; the client does the reverse.

use crate::v1 as pb;
use std::collections::HashMap;
use tissue_scan_core::spec::{DEPTH, POSITION, RGB};
use tissue_scan_core::{
    DepthDtype, Dtype, EnvConfig, EnvError, EnvSpec, Observation, RgbImage, StepInfo, StepResult, TISSUE_NAMES,
    TensorSpec, TissueChoice, TissueMesh, VectorStep, WristImages,
};
use tonic::{Code, Status};

/// Every domain error has exactly one status code.
pub fn status(e: EnvError) -> Status {
    let code = match &e {
        EnvError::InvalidOption { .. } | EnvError::InvalidAction(_) => Code::InvalidArgument,
        EnvError::NotReset | EnvError::EpisodeEnded => Code::FailedPrecondition,
        EnvError::Asset { .. } | EnvError::Render(_) | EnvError::RegionGeneration(_) | EnvError::Failed(_) => {
            Code::Internal
        }
    };
    Status::new(code, e.to_string())
}

/// The wire form of a status, as the `Session` stream answers a request that failed.
pub fn pb_error(s: &Status) -> pb::Error {
    pb::Error { code: s.code() as i32, message: s.message().into() }
}

// ---------------------------------------------------------------------------------------------
// Domain to wire.

/// The domain configuration of a wire config; proto3 zero values mean "default".
pub fn env_config(c: &pb::EnvConfig) -> Result<EnvConfig, Status> {
    let defaults = EnvConfig::default();
    let config = EnvConfig {
        task: if c.task.is_empty() { defaults.task } else { c.task.parse().map_err(status)? },
        tissue: if c.tissue.is_empty() { defaults.tissue } else { c.tissue.parse().map_err(status)? },
        dynamic: c.dynamic,
        max_episode_steps: (c.max_episode_steps > 0).then_some(c.max_episode_steps),
        max_step: if c.max_step == 0.0 { defaults.max_step } else { c.max_step },
        image_size: if c.image_size == 0 { defaults.image_size } else { c.image_size },
        depth: c.depth.unwrap_or(defaults.depth),
        depth_dtype: if c.depth_dtype.is_empty() {
            defaults.depth_dtype
        } else {
            c.depth_dtype.parse().map_err(status)?
        },
        seed: c.seed,
        augmentation: c.augmentation.as_ref().map_or(0.0, |a| a.strength),
    };
    config.validate().map_err(status)?;
    Ok(config)
}

/// The wire form of a configuration, every default filled in.
pub fn pb_config(c: &EnvConfig) -> pb::EnvConfig {
    pb::EnvConfig {
        task: c.task.name().into(),
        tissue: c.tissue.name().into(),
        image_size: c.image_size,
        depth: Some(c.depth),
        dynamic: c.dynamic,
        max_episode_steps: c.episode_steps(),
        max_step: c.max_step,
        seed: c.seed,
        augmentation: Some(pb::Augmentation { strength: c.augmentation }),
        depth_dtype: c.depth_dtype.name().into(),
    }
}

fn pb_dtype(d: Dtype) -> pb::Dtype {
    match d {
        Dtype::Uint8 => pb::Dtype::Uint8,
        Dtype::Uint16 => pb::Dtype::Uint16,
        Dtype::Float32 => pb::Dtype::Float32,
        Dtype::Float64 => pb::Dtype::Float64,
    }
}

fn pb_tensor_spec(t: &TensorSpec) -> pb::TensorSpec {
    pb::TensorSpec {
        name: t.name.clone(),
        dtype: pb_dtype(t.dtype) as i32,
        shape: t.shape.clone(),
        low: t.low.clone(),
        high: t.high.clone(),
        description: t.description.clone(),
    }
}

/// The wire form of an environment's spec.
pub fn pb_spec(env_id: &str, s: &EnvSpec) -> pb::EnvSpec {
    pb::EnvSpec {
        env_id: env_id.into(),
        config: Some(pb_config(&s.config)),
        observations: s.observations.iter().map(pb_tensor_spec).collect(),
        action: Some(pb_tensor_spec(&s.action)),
        max_episode_steps: s.max_episode_steps,
        render_fps: s.render_fps,
        render_width: s.render_width,
        render_height: s.render_height,
    }
}

/// A float32 tensor.
pub fn f32_tensor(shape: &[i64], values: &[f32]) -> pb::Tensor {
    pb::Tensor {
        dtype: pb::Dtype::Float32 as i32,
        shape: shape.to_vec(),
        data: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
    }
}

/// A uint8 tensor.
pub fn u8_tensor(shape: &[i64], values: Vec<u8>) -> pb::Tensor {
    pb::Tensor { dtype: pb::Dtype::Uint8 as i32, shape: shape.to_vec(), data: values }
}

/// An RGB image as a `[height, width, 3]` uint8 tensor.
pub fn pb_image(image: RgbImage) -> pb::Tensor {
    u8_tensor(&[image.height as i64, image.width as i64, 3], image.data)
}

/// The observation as named tensors, depth as `depth_dtype` asks.
pub fn pb_observation(o: Observation, depth_dtype: DepthDtype) -> HashMap<String, pb::Tensor> {
    let mut out = HashMap::from([(POSITION.to_string(), f32_tensor(&[3], &o.position))]);
    if let Some(img) = o.images {
        let n = img.size as i64;
        out.insert(RGB.into(), u8_tensor(&[n, n, 3], img.rgb));
        if let Some(depth) = img.depth {
            let shape = [n, n, 1];
            let tensor = match depth_dtype {
                DepthDtype::Float32 => f32_tensor(&shape, &depth),
                DepthDtype::Uint16 => pb::Tensor {
                    dtype: pb::Dtype::Uint16 as i32,
                    shape: shape.to_vec(),
                    data: DepthDtype::millimetres(&depth).iter().flat_map(|mm| mm.to_le_bytes()).collect(),
                },
            };
            out.insert(DEPTH.into(), tensor);
        }
    }
    out
}

/// The wire form of the step info (and the episode's seed).
pub fn pb_info(i: &StepInfo, episode_seed: u64) -> pb::Info {
    pb::Info {
        step: i.step,
        tissue: i.tissue.into(),
        coverage: i.coverage,
        penalty: i.penalty,
        score: i.score,
        e_mm: i.e_mm,
        mean_e_mm: i.mean_e_mm,
        covered_points: i.covered_points as u64,
        total_points: i.total_points as u64,
        is_success: i.is_success,
        clamped: i.clamped,
        in_contact: i.in_contact,
        tissue_shifted: i.tissue_shifted,
        reward_coverage: i.reward_coverage,
        reward_penalty: i.reward_penalty,
        episode_seed,
    }
}

/// The wire form of a reset: the first observation, its info and the episode's seed.
pub fn pb_reset(o: Observation, i: &StepInfo, episode_seed: u64, depth_dtype: DepthDtype) -> pb::ResetResponse {
    pb::ResetResponse { observation: pb_observation(o, depth_dtype), info: Some(pb_info(i, episode_seed)) }
}

/// The wire form of a step result (and the episode's seed).
pub fn pb_step(r: StepResult, episode_seed: u64, depth_dtype: DepthDtype) -> pb::StepResponse {
    pb::StepResponse {
        info: Some(pb_info(&r.info, episode_seed)),
        observation: pb_observation(r.observation, depth_dtype),
        reward: r.reward,
        terminated: r.terminated,
        truncated: r.truncated,
    }
}

/// Observations of a vector environment: each field's tensors stacked along a new first axis.
pub fn pb_batched_observation(observations: Vec<Observation>, depth_dtype: DepthDtype) -> HashMap<String, pb::Tensor> {
    let n = observations.len() as i64;
    let mut out: HashMap<String, pb::Tensor> = HashMap::new();
    for observation in observations {
        for (name, t) in pb_observation(observation, depth_dtype) {
            let batched = out.entry(name).or_insert_with(|| pb::Tensor {
                dtype: t.dtype,
                shape: [n].into_iter().chain(t.shape.iter().copied()).collect(),
                data: Vec::with_capacity(t.data.len() * n as usize),
            });
            batched.data.extend_from_slice(&t.data);
        }
    }
    out
}

/// The wire form of a vector reset: each environment's observation, info and episode seed.
pub fn pb_vector_reset(results: Vec<(Observation, StepInfo, u64)>, depth_dtype: DepthDtype) -> pb::VectorResetResponse {
    let infos = results.iter().map(|(_, info, seed)| pb_info(info, *seed)).collect();
    let observation = pb_batched_observation(results.into_iter().map(|(o, _, _)| o).collect(), depth_dtype);
    pb::VectorResetResponse { observation, infos }
}

/// The wire form of a vector step.
pub fn pb_vector_step(steps: Vec<VectorStep>, depth_dtype: DepthDtype) -> pb::VectorStepResponse {
    let mut r = pb::VectorStepResponse::default();
    let mut observations = Vec::with_capacity(steps.len());
    for s in steps {
        r.rewards.push(s.result.reward);
        r.terminated.push(s.result.terminated);
        r.truncated.push(s.result.truncated);
        r.infos.push(pb_info(&s.result.info, s.episode_seed));
        r.reset.push(s.reset);
        observations.push(s.result.observation);
    }
    r.observation = pb_batched_observation(observations, depth_dtype);
    r
}

/// The wire form of a tissue model: its name, triangle count and bounding-box extent.
pub fn pb_tissue(m: &TissueMesh) -> pb::Tissue {
    let (lo, hi) = m.bounds();
    pb::Tissue {
        name: m.name.clone(),
        triangles: m.triangles.len() as u32,
        size: (0..3).map(|k| hi[k] - lo[k]).collect(),
    }
}

// ---------------------------------------------------------------------------------------------
// Wire to domain.

/// The values of a float tensor (float32 or float64), checked against its shape.
pub fn floats(t: &pb::Tensor, name: &'static str) -> Result<Vec<f32>, Status> {
    let (size, decode): (usize, fn(&[u8]) -> f32) = match pb::Dtype::try_from(t.dtype) {
        Ok(pb::Dtype::Float32) => (4, |b| f32::from_le_bytes(b.try_into().unwrap())),
        Ok(pb::Dtype::Float64) => (8, |b| f64::from_le_bytes(b.try_into().unwrap()) as f32),
        _ => {
            return Err(Status::invalid_argument(format!(
                "invalid `{name}`: dtype {} is not float32 or float64",
                t.dtype
            )));
        }
    };
    check_data_length(t, size, name)?;
    Ok(t.data.chunks_exact(size).map(decode).collect())
}

/// Checks that a tensor's data holds exactly its shape's elements of `element_bytes` each. The
/// shape is the client's: its product is computed with checked arithmetic, so a shape such as
/// `[3, 2^62]` is an error naming the field, never an overflow.
fn check_data_length(t: &pb::Tensor, element_bytes: usize, name: &str) -> Result<(), Status> {
    let expected = t.shape.iter().try_fold(element_bytes, |bytes, &d| bytes.checked_mul(usize::try_from(d).ok()?));
    if expected == Some(t.data.len()) {
        return Ok(());
    }
    Err(Status::invalid_argument(format!("invalid `{name}`: {} bytes do not hold shape {:?}", t.data.len(), t.shape)))
}

/// The action carried by a step request: three finite values (the core checks the values).
pub fn action(t: Option<&pb::Tensor>) -> Result<Vec<f32>, Status> {
    let t = t.ok_or_else(|| Status::invalid_argument("invalid `action`: missing"))?;
    let values = floats(t, "action")?;
    if t.shape != [3] {
        return Err(Status::invalid_argument(format!("invalid `action`: shape {:?}, expected [3]", t.shape)));
    }
    Ok(values)
}

/// The actions of a vector step: `[n, 3]` finite values (the core checks the values).
pub fn actions(t: Option<&pb::Tensor>, n: usize) -> Result<Vec<[f32; 3]>, Status> {
    let t = t.ok_or_else(|| Status::invalid_argument("invalid `actions`: missing"))?;
    let values = floats(t, "actions")?;
    if t.shape != [n as i64, 3] {
        return Err(Status::invalid_argument(format!("invalid `actions`: shape {:?}, expected [{n}, 3]", t.shape)));
    }
    Ok(values.chunks_exact(3).map(|a| [a[0], a[1], a[2]]).collect())
}

/// An expert action from the wire: exactly three values.
pub fn action3(t: Option<pb::Tensor>) -> Result<[f32; 3], Status> {
    let values = floats(&t.unwrap_or_default(), "action")?;
    values.try_into().map_err(|_| Status::internal("expert action is not 3 values"))
}

/// Expert targets from the wire: `[n, 3]` float32.
pub fn targets(t: Option<pb::Tensor>, n: usize) -> Result<Vec<[f32; 3]>, Status> {
    let t = t.unwrap_or_default();
    if t.shape != [n as i64, 3] {
        return Err(Status::internal(format!("expert targets of shape {:?}, expected [{n}, 3]", t.shape)));
    }
    Ok(floats(&t, "action")?.chunks_exact(3).map(|a| [a[0], a[1], a[2]]).collect())
}

/// The tissue override of reset options ("" = none).
pub fn reset_tissue(o: Option<&pb::ResetOptions>) -> Result<Option<TissueChoice>, Status> {
    match o.map(|o| o.tissue.as_str()) {
        None | Some("") => Ok(None),
        Some(name) => name.parse().map(Some).map_err(status),
    }
}

/// Depth in metres from a float tensor (metres) or a uint16 one (millimetres).
fn depth_metres(t: &pb::Tensor) -> Result<Vec<f32>, Status> {
    if t.dtype != pb::Dtype::Uint16 as i32 {
        return floats(t, "depth");
    }
    check_data_length(t, 2, "depth")?;
    Ok(t.data.chunks_exact(2).map(|b| f32::from(u16::from_le_bytes([b[0], b[1]])) / 1000.0).collect())
}

/// The wire form of a tissue override.
pub fn pb_reset_options(tissue: Option<TissueChoice>) -> pb::ResetOptions {
    pb::ResetOptions { tissue: tissue.map(|t| t.name()).unwrap_or_default().into() }
}

/// A domain observation from named tensors.
pub fn observation(mut m: HashMap<String, pb::Tensor>) -> Result<Observation, Status> {
    let position = m.get(POSITION).map(|t| floats(t, "position")).transpose()?.unwrap_or_default();
    let position: [f32; 3] = position.try_into().map_err(|_| Status::internal("observation without a 3-D position"))?;
    let images = match m.remove(RGB) {
        Some(rgb) => {
            let size = rgb.shape.first().copied().unwrap_or(0) as u32;
            let depth = m.get(DEPTH).map(depth_metres).transpose()?;
            Some(WristImages { size, rgb: rgb.data, depth })
        }
        None => None,
    };
    Ok(Observation { position, images })
}

/// A domain step info from the wire (the tissue name is one of the five).
pub fn step_info(i: &pb::Info) -> StepInfo {
    StepInfo {
        step: i.step,
        tissue: TISSUE_NAMES.iter().find(|n| **n == i.tissue).copied().unwrap_or("unknown"),
        coverage: i.coverage,
        penalty: i.penalty,
        score: i.score,
        e_mm: i.e_mm,
        mean_e_mm: i.mean_e_mm,
        covered_points: i.covered_points as usize,
        total_points: i.total_points as usize,
        is_success: i.is_success,
        clamped: i.clamped,
        in_contact: i.in_contact,
        tissue_shifted: i.tissue_shifted,
        reward_coverage: i.reward_coverage,
        reward_penalty: i.reward_penalty,
    }
}

/// A domain step result from the wire.
pub fn step_result(r: pb::StepResponse) -> Result<StepResult, Status> {
    Ok(StepResult {
        info: step_info(&r.info.unwrap_or_default()),
        observation: observation(r.observation)?,
        reward: r.reward,
        terminated: r.terminated,
        truncated: r.truncated,
    })
}

/// An RGB image from a `[height, width, 3]` uint8 tensor.
pub fn image(t: Option<pb::Tensor>) -> RgbImage {
    let t = t.unwrap_or_default();
    let (height, width) = (*t.shape.first().unwrap_or(&0) as u32, *t.shape.get(1).unwrap_or(&0) as u32);
    RgbImage { width, height, data: t.data }
}

fn dtype(d: i32) -> Result<Dtype, Status> {
    match pb::Dtype::try_from(d) {
        Ok(pb::Dtype::Uint8) => Ok(Dtype::Uint8),
        Ok(pb::Dtype::Uint16) => Ok(Dtype::Uint16),
        Ok(pb::Dtype::Float32) => Ok(Dtype::Float32),
        Ok(pb::Dtype::Float64) => Ok(Dtype::Float64),
        _ => Err(Status::internal(format!("unknown dtype {d} in the spec"))),
    }
}

fn tensor_spec(t: pb::TensorSpec) -> Result<TensorSpec, Status> {
    Ok(TensorSpec {
        name: t.name,
        dtype: dtype(t.dtype)?,
        shape: t.shape,
        low: t.low,
        high: t.high,
        description: t.description,
    })
}

/// A domain spec from the wire, with the environment's id.
pub fn spec(s: pb::EnvSpec) -> Result<(String, EnvSpec), Status> {
    let config = env_config(&s.config.unwrap_or_default())?;
    let spec = EnvSpec {
        config,
        observations: s.observations.into_iter().map(tensor_spec).collect::<Result<_, _>>()?,
        action: tensor_spec(s.action.ok_or_else(|| Status::internal("spec without an action"))?)?,
        max_episode_steps: s.max_episode_steps,
        render_fps: s.render_fps,
        render_width: s.render_width,
        render_height: s.render_height,
    };
    Ok((s.env_id, spec))
}

/// The observations of a vector environment, one per environment, from batched tensors.
pub fn batched_observation(m: HashMap<String, pb::Tensor>, n: usize) -> Result<Vec<Observation>, Status> {
    let mut split: Vec<HashMap<String, pb::Tensor>> = vec![HashMap::new(); n];
    for (name, t) in m {
        let chunk = t.data.len() / n.max(1);
        if t.shape.first() != Some(&(n as i64)) || chunk * n != t.data.len() {
            return Err(Status::internal(format!("observation `{name}` of shape {:?} is not batched by {n}", t.shape)));
        }
        for (one, data) in split.iter_mut().zip(t.data.chunks_exact(chunk.max(1))) {
            one.insert(name.clone(), pb::Tensor { dtype: t.dtype, shape: t.shape[1..].to_vec(), data: data.to_vec() });
        }
    }
    split.into_iter().map(observation).collect()
}

/// A vector reset from the wire: each environment's observation, info and episode seed.
pub fn vector_reset(r: pb::VectorResetResponse, n: usize) -> Result<Vec<(Observation, StepInfo, u64)>, Status> {
    if r.infos.len() != n {
        return Err(Status::internal(format!("{} infos for {n} environments", r.infos.len())));
    }
    let observations = batched_observation(r.observation, n)?;
    Ok(observations.into_iter().zip(&r.infos).map(|(o, i)| (o, step_info(i), i.episode_seed)).collect())
}

/// A vector step from the wire.
pub fn vector_steps(r: pb::VectorStepResponse, n: usize) -> Result<Vec<VectorStep>, Status> {
    let lengths = [r.rewards.len(), r.terminated.len(), r.truncated.len(), r.infos.len(), r.reset.len()];
    if lengths.iter().any(|&l| l != n) {
        return Err(Status::internal(format!("vector step answers {lengths:?} values for {n} environments")));
    }
    let observations = batched_observation(r.observation, n)?;
    Ok(observations
        .into_iter()
        .enumerate()
        .map(|(i, observation)| VectorStep {
            result: StepResult {
                observation,
                reward: r.rewards[i],
                terminated: r.terminated[i],
                truncated: r.truncated[i],
                info: step_info(&r.infos[i]),
            },
            reset: r.reset[i],
            episode_seed: r.infos[i].episode_seed,
        })
        .collect())
}

#[cfg(test)]
mod tests {
    //! Domain -> wire -> domain is the identity, with a value other than the default in every
    //! field, so that a field one direction drops or mixes up fails here.

    use super::*;
    use tissue_scan_core::Task;
    use tissue_scan_core::tissue::RenderLod;

    /// Every field set, none to its default, no two numbers alike.
    fn sample_info() -> StepInfo {
        StepInfo {
            step: 17,
            tissue: "colon",
            coverage: 0.625,
            penalty: 0.125,
            score: 0.5,
            e_mm: 1.75,
            mean_e_mm: 2.25,
            covered_points: 321,
            total_points: 654,
            is_success: true,
            clamped: true,
            in_contact: true,
            tissue_shifted: true,
            reward_coverage: 0.0625,
            reward_penalty: -0.03125,
        }
    }

    /// Every field away from `EnvConfig::default()`, and valid.
    fn sample_config() -> EnvConfig {
        EnvConfig {
            task: Task::Raster,
            tissue: TissueChoice::Named(3),
            dynamic: true,
            max_episode_steps: Some(77),
            max_step: 0.0125,
            image_size: 48,
            depth: false,
            depth_dtype: DepthDtype::Uint16,
            seed: Some(987_654_321),
            augmentation: 0.375,
        }
    }

    fn sample_tensor_spec(name: &str, dtype: Dtype, shape: &[i64]) -> TensorSpec {
        TensorSpec {
            name: name.into(),
            dtype,
            shape: shape.to_vec(),
            low: vec![-1.5, -2.5],
            high: vec![3.5, 4.5],
            description: format!("the {name}"),
        }
    }

    fn sample_observation(size: u32, salt: u8) -> Observation {
        let pixels = (size * size) as usize;
        Observation {
            position: [0.125 + salt as f32, -0.25, 0.0625],
            images: Some(WristImages {
                size,
                rgb: (0..pixels * 3).map(|i| (i as u8).wrapping_mul(7).wrapping_add(salt)).collect(),
                depth: Some((0..pixels).map(|i| 0.07 + 0.001 * (i as f32) + 0.0001 * salt as f32).collect()),
            }),
        }
    }

    fn sample_result(salt: u8) -> StepResult {
        StepResult {
            observation: sample_observation(4, salt),
            reward: -0.75 + salt as f64,
            terminated: salt.is_multiple_of(2),
            truncated: !salt.is_multiple_of(2),
            info: StepInfo { step: 17 + salt as u32, ..sample_info() },
        }
    }

    #[test]
    fn step_info_and_episode_seed_round_trip() {
        let wire = pb_info(&sample_info(), 123_456_789_012);
        assert_eq!(step_info(&wire), sample_info());
        assert_eq!(wire.episode_seed, 123_456_789_012);
        // Each tissue name comes back as itself.
        for name in TISSUE_NAMES {
            assert_eq!(step_info(&pb_info(&StepInfo { tissue: name, ..sample_info() }, 0)).tissue, name);
        }
    }

    #[test]
    fn env_config_round_trips() {
        assert_eq!(env_config(&pb_config(&sample_config())).unwrap(), sample_config());
        for (task, tissue) in [(Task::Contour, TissueChoice::All), (Task::Raster, TissueChoice::Named(0))] {
            let c = EnvConfig { task, tissue, depth: true, depth_dtype: DepthDtype::Float32, ..sample_config() };
            assert_eq!(env_config(&pb_config(&c)).unwrap(), c);
        }
        // The wire form fills every default in: an unset episode length comes back as the task's.
        let unset = EnvConfig { max_episode_steps: None, ..sample_config() };
        let back = env_config(&pb_config(&unset)).unwrap();
        assert_eq!(back, EnvConfig { max_episode_steps: Some(Task::Raster.default_max_episode_steps()), ..unset });
    }

    #[test]
    fn env_spec_and_its_id_round_trip() {
        let spec = EnvSpec {
            config: sample_config(),
            observations: vec![
                sample_tensor_spec("rgb", Dtype::Uint8, &[48, 48, 3]),
                sample_tensor_spec("depth", Dtype::Uint16, &[48, 48, 1]),
                sample_tensor_spec("position", Dtype::Float32, &[3]),
                sample_tensor_spec("extra", Dtype::Float64, &[2, 5]),
            ],
            action: sample_tensor_spec("action", Dtype::Float64, &[3]),
            max_episode_steps: 77,
            render_fps: 12.5,
            render_width: 320,
            render_height: 200,
        };
        let (id, back) = super::spec(pb_spec("env-7-abc", &spec)).unwrap();
        assert_eq!((id.as_str(), back), ("env-7-abc", spec));
    }

    #[test]
    fn step_result_and_reset_round_trip() {
        let r = sample_result(1);
        assert_eq!(step_result(pb_step(r.clone(), 5, DepthDtype::Float32)).unwrap(), r);
        let wire = pb_reset(r.observation.clone(), &r.info, 99, DepthDtype::Float32);
        let info = wire.info.clone().unwrap();
        assert_eq!(
            (observation(wire.observation).unwrap(), step_info(&info), info.episode_seed),
            (r.observation, r.info, 99)
        );
        // Without images, the position alone.
        let bare = Observation { position: [1.0, 2.0, 3.0], images: None };
        assert_eq!(observation(pb_observation(bare.clone(), DepthDtype::Float32)).unwrap(), bare);
    }

    #[test]
    fn uint16_depth_comes_back_within_half_a_millimetre() {
        let o = sample_observation(4, 2);
        let back = observation(pb_observation(o.clone(), DepthDtype::Uint16)).unwrap().images.unwrap();
        let sent = o.images.unwrap();
        assert_eq!((back.size, &back.rgb), (sent.size, &sent.rgb));
        for (a, b) in sent.depth.unwrap().iter().zip(&back.depth.unwrap()) {
            assert!((a - b).abs() <= 0.0005 + 1e-6, "{a} m came back as {b} m");
        }
    }

    #[test]
    fn vector_reset_and_step_round_trip() {
        let resets: Vec<(Observation, StepInfo, u64)> = (0..3)
            .map(|i| (sample_observation(4, i), StepInfo { step: 10 + i as u32, ..sample_info() }, 40 + i as u64))
            .collect();
        assert_eq!(vector_reset(pb_vector_reset(resets.clone(), DepthDtype::Float32), 3).unwrap(), resets);

        let steps: Vec<VectorStep> = (0..3)
            .map(|i| VectorStep { result: sample_result(i), reset: i == 1, episode_seed: 70 + i as u64 })
            .collect();
        let back = vector_steps(pb_vector_step(steps.clone(), DepthDtype::Float32), 3).unwrap();
        assert_eq!(back.len(), 3);
        for (b, s) in back.iter().zip(&steps) {
            assert_eq!((&b.result, b.reset, b.episode_seed), (&s.result, s.reset, s.episode_seed));
        }
    }

    #[test]
    fn image_and_reset_options_round_trip() {
        let picture = RgbImage { width: 5, height: 3, data: (0..45).collect() };
        assert_eq!(image(Some(pb_image(picture.clone()))), picture);
        for tissue in [None, Some(TissueChoice::All), Some(TissueChoice::Named(4))] {
            assert_eq!(reset_tissue(Some(&pb_reset_options(tissue))).unwrap(), tissue);
        }
    }

    #[test]
    fn a_tissue_goes_out_as_its_name_triangles_and_extent() {
        let mesh = TissueMesh {
            name: "kidney".into(),
            positions: vec![[-0.5, 0.25, 0.0], [1.5, -0.75, 0.125], [0.0, 0.0, 0.5]],
            uvs: vec![[0.0; 2]; 3],
            triangles: vec![[0, 1, 2], [2, 1, 0]],
            render_lod: RenderLod { positions: vec![], uvs: vec![], triangles: vec![] },
            texture: vec![0; 3],
            texture_size: 1,
        };
        assert_eq!(pb_tissue(&mesh), pb::Tissue { name: "kidney".into(), triangles: 2, size: vec![2.0, 1.0, 0.5] });
    }

    #[test]
    fn a_failed_request_goes_out_as_its_code_and_message() {
        let e = pb_error(&status(EnvError::NotReset));
        assert_eq!((e.code, e.message), (Code::FailedPrecondition as i32, EnvError::NotReset.to_string()));
    }
}
