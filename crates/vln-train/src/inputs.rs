//! Tensors of a batched step: padded instruction tokens, the language rows of the agents still
//! walking, and the candidate/angle inputs of their observations.

use candle_core::{DType, Device, Tensor};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use vln_env::Candidate;
use vln_model::{angle_feature, LanguageBatch};

use crate::error::{Result, TrainError};

/// Padded token ids `[B, T]` (u32, 0 as padding) and their 0/1 validity `[B, T]` (f32).
pub fn token_batch(seqs: &[&[u32]], device: &Device) -> Result<(Tensor, Tensor)> {
    let b = seqs.len();
    let t = seqs.iter().map(|s| s.len()).max().unwrap_or(0);
    if b == 0 || t < 2 {
        return Err(TrainError::Data(
            "a batch needs at least one instruction of two or more tokens".into(),
        ));
    }
    let mut ids = vec![0u32; b * t];
    let mut valid = vec![0f32; b * t];
    for (i, s) in seqs.iter().enumerate() {
        ids[i * t..i * t + s.len()].copy_from_slice(s);
        valid[i * t..i * t + s.len()].fill(1.0);
    }
    Ok((
        Tensor::from_vec(ids, (b, t), device)?,
        Tensor::from_vec(valid, (b, t), device)?,
    ))
}

/// The rows `index` (positions in the batch) of a language batch; the whole batch is returned
/// as is when `index` is `0..B`. Differentiable (index_select).
pub fn select_language(lang: &LanguageBatch, index: &[usize]) -> Result<LanguageBatch> {
    let b = lang.len();
    if index.len() == b && index.iter().enumerate().all(|(i, &j)| i == j) {
        return Ok(lang.clone());
    }
    let idx: Vec<u32> = index.iter().map(|&i| i as u32).collect();
    let idx = Tensor::from_vec(idx, index.len(), lang.rows.device())?;
    let sel = |t: &Tensor| t.contiguous()?.index_select(&idx, 0);
    let kv = lang
        .kv
        .iter()
        .map(|kv| {
            Ok(vln_model::bert::LayerKv {
                keys_t: sel(&kv.keys_t)?,
                values: sel(&kv.values)?,
            })
        })
        .collect::<Result<Vec<_>>>()?;
    Ok(LanguageBatch {
        rows: sel(&lang.rows)?,
        valid: sel(&lang.valid)?,
        mask: sel(&lang.mask)?,
        initial_state: sel(&lang.initial_state)?,
        kv,
    })
}

/// One agent's observation: the panorama (36 x D, view-major), the candidates and the agent's
/// heading and elevation.
#[derive(Clone, Copy, Debug)]
pub struct ObservationRef<'a> {
    /// The 36 x D panorama features.
    pub panorama: &'a [f32],
    /// Navigable candidates (STOP is added after them).
    pub candidates: &'a [Candidate],
    /// Absolute heading, radians.
    pub heading: f64,
    /// Elevation, radians.
    pub elevation: f64,
    /// Environment dropout: a per-channel factor (0 or 1/(1-p)) applied to every candidate
    /// feature of this agent's episode, the same at every step (`None`: no environment dropout).
    pub channel_scale: Option<&'a [f32]>,
    /// Environment shift: a per-channel offset added to every candidate feature of this
    /// agent's episode before the dropouts, then clamped at zero (`None`: no shift).
    pub channel_shift: Option<&'a [f32]>,
}

/// A seeded environment-dropout mask of `dim` channels: each is dropped (0) with probability
/// `p`, the others are scaled by `1/(1-p)`. Drawn once per episode, so every view the agent
/// sees in that house loses the same channels (EnvDrop's environmental dropout), unlike
/// per-element feature dropout, which draws a new mask for every value.
pub fn environment_mask(dim: usize, p: f64, rng: &mut ChaCha8Rng) -> Vec<f32> {
    let keep = (1.0 / (1.0 - p)) as f32;
    (0..dim)
        .map(|_| if rng.random::<f64>() < p { 0.0 } else { keep })
        .collect()
}

/// A seeded environment shift of `dim` channels, each drawn from N(0, sigma^2) (Box-Muller).
/// Drawn once per episode and added to every view the agent sees there, like a house with
/// another decor: the features' appearance changes while what lies where does not.
pub fn environment_shift(dim: usize, sigma: f64, rng: &mut ChaCha8Rng) -> Vec<f32> {
    (0..dim)
        .map(|_| {
            let u1 = 1.0 - rng.random::<f64>(); // (0, 1]: the log stays finite
            let u2 = rng.random::<f64>();
            (sigma * (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32
        })
        .collect()
}

fn check_channels(what: &str, v: &[f32], dim: usize) -> Result<()> {
    if v.len() == dim {
        return Ok(());
    }
    Err(TrainError::Features(format!(
        "{what} of {} channels, expected {dim}",
        v.len()
    )))
}

/// The step tensors of a set of observations.
#[derive(Clone, Debug)]
pub struct StepTensors {
    /// Agent angle features `[n, A]`.
    pub agent_angle: Tensor,
    /// Candidate inputs `[n, C, D + A]` (STOP row zero).
    pub candidates: Tensor,
    /// 1 for candidates and STOP, 0 for padding `[n, C]`.
    pub valid: Tensor,
}

/// Builds the step tensors exactly as the server does from a client's observation: each
/// candidate takes the feature of its view and the angle feature of its relative heading and
/// elevation; STOP is an all-zero row after the candidates. With `dropout = Some((rng, p))`
/// the visual part is dropped (and rescaled by 1/(1-p)) element-wise from the seeded RNG; an
/// observation's `channel_shift` (environment shift) is added before it and clamped at zero,
/// its `channel_scale` (environment dropout) multiplies the result channel by channel.
pub fn step_tensors(
    observations: &[ObservationRef<'_>],
    dim: usize,
    angle_size: usize,
    mut dropout: Option<(&mut ChaCha8Rng, f64)>,
    device: &Device,
) -> Result<StepTensors> {
    let n = observations.len();
    let c_max = observations
        .iter()
        .map(|o| o.candidates.len())
        .max()
        .unwrap_or(0)
        + 1;
    let width = dim + angle_size;
    let mut cand = vec![0f32; n * c_max * width];
    let mut valid = vec![0f32; n * c_max];
    let mut agent = Vec::with_capacity(n * angle_size);
    for (i, o) in observations.iter().enumerate() {
        if o.panorama.len() != vln_env::VIEWS * dim {
            return Err(TrainError::Features(format!(
                "panorama of {} floats, expected {} (36 x {dim})",
                o.panorama.len(),
                vln_env::VIEWS * dim
            )));
        }
        if let Some(shift) = o.channel_shift {
            check_channels("environment-shift offset", shift, dim)?;
        }
        if let Some(scale) = o.channel_scale {
            check_channels("environment-dropout mask", scale, dim)?;
        }
        agent.extend(angle_feature(
            o.heading as f32,
            o.elevation as f32,
            angle_size,
        ));
        for (j, c) in o.candidates.iter().enumerate() {
            let row = &mut cand[(i * c_max + j) * width..(i * c_max + j + 1) * width];
            let view = &o.panorama[c.view_index * dim..(c.view_index + 1) * dim];
            let visual = &mut row[..dim];
            visual.copy_from_slice(view);
            if let Some(shift) = o.channel_shift {
                for (dst, &k) in visual.iter_mut().zip(shift) {
                    *dst = (*dst + k).max(0.0);
                }
            }
            if let Some((rng, p)) = dropout.as_mut() {
                if *p > 0.0 {
                    let keep = 1.0 / (1.0 - *p) as f32;
                    for dst in visual.iter_mut() {
                        *dst = if rng.random::<f64>() < *p {
                            0.0
                        } else {
                            *dst * keep
                        };
                    }
                }
            }
            if let Some(scale) = o.channel_scale {
                for (dst, &k) in visual.iter_mut().zip(scale) {
                    *dst *= k;
                }
            }
            row[dim..].copy_from_slice(&angle_feature(
                c.heading as f32,
                c.elevation as f32,
                angle_size,
            ));
        }
        valid[i * c_max..i * c_max + o.candidates.len() + 1].fill(1.0);
    }
    Ok(StepTensors {
        agent_angle: Tensor::from_vec(agent, (n, angle_size), device)?,
        candidates: Tensor::from_vec(cand, (n, c_max, width), device)?,
        valid: Tensor::from_vec(valid, (n, c_max), device)?,
    })
}

/// The 0/1 validity `[n, C]` as a u8 mask tensor.
pub fn valid_mask(valid: &Tensor) -> Result<Tensor> {
    Ok(valid.ne(0f32)?.to_dtype(DType::U8)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A candidate in view `view_index` at relative heading `heading`.
    fn candidate(view_index: usize, heading: f64) -> Candidate {
        Candidate {
            viewpoint: 1,
            viewpoint_id: "b".into(),
            view_index,
            heading,
            elevation: 0.0,
            distance: 1.0,
        }
    }

    /// An observation at elevation 0 without environment dropout or shift.
    fn observation<'a>(
        panorama: &'a [f32],
        candidates: &'a [Candidate],
        heading: f64,
    ) -> ObservationRef<'a> {
        ObservationRef {
            panorama,
            candidates,
            heading,
            elevation: 0.0,
            channel_scale: None,
            channel_shift: None,
        }
    }

    #[test]
    fn token_batch_pads_with_zero_and_marks_validity() {
        let (ids, valid) = token_batch(&[&[101, 5, 102], &[101, 102]], &Device::Cpu).unwrap();
        assert_eq!(
            ids.to_vec2::<u32>().unwrap(),
            vec![vec![101, 5, 102], vec![101, 102, 0]]
        );
        assert_eq!(
            valid.to_vec2::<f32>().unwrap(),
            vec![vec![1., 1., 1.], vec![1., 1., 0.]]
        );
    }

    #[test]
    fn step_tensors_place_views_angles_and_stop() {
        let dim = 2;
        let panorama: Vec<f32> = (0..36 * dim).map(|i| i as f32).collect();
        let cands = vec![candidate(13, 0.5)];
        let obs = [
            observation(&panorama, &cands, 1.0),
            observation(&panorama, &[], 0.0),
        ];
        let t = step_tensors(&obs, dim, 4, None, &Device::Cpu).unwrap();
        let c = t.candidates.to_vec3::<f32>().unwrap();
        // Candidate 0 of agent 0: view 13's features, then [sin .5, cos .5, sin 0, cos 0].
        assert_eq!(&c[0][0][..2], &[26.0, 27.0]);
        assert!((c[0][0][2] - 0.5f32.sin()).abs() < 1e-6);
        assert!((c[0][0][3] - 0.5f32.cos()).abs() < 1e-6);
        assert_eq!(c[0][0][5], 1.0);
        // STOP rows are zero; agent 1 has STOP at row 0 and padding at row 1.
        assert!(c[0][1].iter().all(|&v| v == 0.0));
        assert_eq!(
            t.valid.to_vec2::<f32>().unwrap(),
            vec![vec![1., 1.], vec![1., 0.]]
        );
        let a = t.agent_angle.to_vec2::<f32>().unwrap();
        assert!((a[0][0] - 1f32.sin()).abs() < 1e-6);
    }

    #[test]
    fn environment_mask_drops_about_p_and_rescales_the_rest() {
        use rand::SeedableRng;
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let m = environment_mask(4000, 0.25, &mut rng);
        let dropped = m.iter().filter(|&&k| k == 0.0).count();
        // Binomial(4000, 0.25): mean 1000, sd 27.
        assert!((880..1120).contains(&dropped), "{dropped}");
        assert!(m.iter().all(|&k| k == 0.0 || (k - 4.0 / 3.0).abs() < 1e-6));
        // The same seed gives the same mask, another seed another one.
        let again = environment_mask(4000, 0.25, &mut ChaCha8Rng::seed_from_u64(7));
        let other = environment_mask(4000, 0.25, &mut ChaCha8Rng::seed_from_u64(8));
        assert_eq!(m, again);
        assert_ne!(m, other);
    }

    #[test]
    fn channel_scale_multiplies_every_candidate_of_its_agent_only() {
        let dim = 3;
        let panorama: Vec<f32> = (0..36 * dim).map(|i| i as f32).collect();
        let cands = vec![candidate(2, 0.0), candidate(30, 0.0)];
        let scale = [0.0f32, 2.0, 1.0];
        let obs = [
            ObservationRef {
                channel_scale: Some(&scale),
                ..observation(&panorama, &cands, 0.0)
            },
            observation(&panorama, &cands, 0.0),
        ];
        let c = step_tensors(&obs, dim, 4, None, &Device::Cpu)
            .unwrap()
            .candidates
            .to_vec3::<f32>()
            .unwrap();
        // view 2 holds 6, 7, 8; view 30 holds 90, 91, 92
        assert_eq!(&c[0][0][..3], &[0.0, 14.0, 8.0]);
        assert_eq!(&c[0][1][..3], &[0.0, 182.0, 92.0]);
        assert_eq!(&c[1][0][..3], &[6.0, 7.0, 8.0]);
        // the angle part is not masked
        assert_eq!(c[0][0][4], 1.0);
        let short = [1.0f32; 2];
        let bad = [ObservationRef {
            channel_scale: Some(&short),
            ..obs[0]
        }];
        let e = step_tensors(&bad, dim, 4, None, &Device::Cpu).unwrap_err();
        assert!(e.to_string().contains("environment-dropout"), "{e}");
    }

    #[test]
    fn environment_shift_is_gaussian_with_the_given_deviation() {
        use rand::SeedableRng;
        let v = environment_shift(20000, 0.3, &mut ChaCha8Rng::seed_from_u64(3));
        let n = v.len() as f64;
        let mean = v.iter().map(|&x| x as f64).sum::<f64>() / n;
        let var = v.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / n;
        // mean: sd 0.3/sqrt(20000) = 0.002; deviation within 3%
        assert!(mean.abs() < 0.01, "{mean}");
        assert!((var.sqrt() - 0.3).abs() < 0.01, "{}", var.sqrt());
        let beyond = v.iter().filter(|&&x| x.abs() > 0.6).count() as f64 / n;
        assert!((beyond - 0.0455).abs() < 0.006, "two-sigma tail {beyond}");
    }

    #[test]
    fn channel_shift_is_added_before_the_scale_and_clamped_at_zero() {
        let dim = 3;
        let panorama: Vec<f32> = (0..36 * dim).map(|i| i as f32).collect();
        let cands = vec![candidate(2, 0.0)];
        let shift = [-10.0f32, 0.5, -7.5];
        let scale = [2.0f32, 2.0, 0.0];
        let o = ObservationRef {
            channel_shift: Some(&shift),
            ..observation(&panorama, &cands, 0.0)
        };
        let row = |o: ObservationRef<'_>| {
            step_tensors(&[o], dim, 4, None, &Device::Cpu)
                .unwrap()
                .candidates
                .to_vec3::<f32>()
                .unwrap()[0][0][..3]
                .to_vec()
        };
        // view 2 holds 6, 7, 8
        assert_eq!(row(o), vec![0.0, 7.5, 0.5]);
        let both = ObservationRef {
            channel_scale: Some(&scale),
            ..o
        };
        assert_eq!(row(both), vec![0.0, 15.0, 0.0]);
        let bad = ObservationRef {
            channel_shift: Some(&shift[..2]),
            ..o
        };
        let e = step_tensors(&[bad], dim, 4, None, &Device::Cpu).unwrap_err();
        assert!(e.to_string().contains("environment-shift"), "{e}");
    }
}
