//! The domain of one step, between the wire and the model: what validation makes of a
//! request (an [`Observation`] and its [`Candidate`]s, checked once, in
//! [`crate::validate::observation`]), what the compute engine is asked ([`StepJob`], or
//! token ids to encode) and what it answers ([`StepResult`], [`Encoded`]), and the reply
//! built from them ([`reply`]).
//!
//! Past validation nothing checks these values again: an [`Observation`] can only be built
//! from checked parts, so the engine hands them to the model as they are.

use std::sync::Arc;

use vln_api::StepResponse;

use crate::error::{Result, ServiceError};

/// Views per panorama.
pub const VIEWS: usize = 36;

/// A navigable candidate of a validated observation.
#[derive(Debug, Clone, PartialEq)]
pub struct Candidate {
    /// The panorama view it lies in, 0..36.
    pub view_index: usize,
    /// Heading relative to the agent's, radians (finite).
    pub heading: f32,
    /// Elevation, radians (finite).
    pub elevation: f32,
    /// Where it leads (echoed in the reply as `action_viewpoint_id`; may be empty).
    pub viewpoint_id: String,
}

/// A validated observation: the features of the views its candidates lie in (D finite floats
/// each), finite angles, at most [`crate::validate::MAX_CANDIDATES`] candidates each in a view
/// 0..36. By value it holds the whole 36 x D panorama the request carried; by reference only
/// the candidates' views, read from the feature store (the model reads no other view).
#[derive(Debug, Clone, PartialEq)]
pub struct Observation {
    /// The held views, D floats each, in slot order.
    features: Vec<f32>,
    /// For each of the 36 views, its place in `features` (in views of D), or [`NOT_HELD`].
    slot: [u8; VIEWS],
    /// Floats per view.
    dim: usize,
    heading: f32,
    elevation: f32,
    candidates: Vec<Candidate>,
}

/// `Observation::slot` of a view that is not held.
const NOT_HELD: u8 = u8::MAX;

impl Default for Observation {
    /// No views, no candidates.
    fn default() -> Self {
        Self {
            features: Vec::new(),
            slot: [NOT_HELD; VIEWS],
            dim: 0,
            heading: 0.0,
            elevation: 0.0,
            candidates: Vec::new(),
        }
    }
}

impl Observation {
    /// Wraps parts that validation has checked (only [`crate::validate::observation`] and
    /// tests build observations): the whole panorama, 36 x D floats, view-major.
    pub(crate) fn from_checked(
        features: Vec<f32>,
        heading: f32,
        elevation: f32,
        candidates: Vec<Candidate>,
    ) -> Self {
        Self {
            dim: features.len() / VIEWS,
            features,
            slot: std::array::from_fn(|v| v as u8),
            heading,
            elevation,
            candidates,
        }
    }

    /// Wraps checked parts that hold only some views: `features` is `views.len()` rows of
    /// `dim` floats, row `i` the features of view `views[i]` (each `< 36`, no repeats), and
    /// every candidate's view is among them.
    pub(crate) fn from_checked_views(
        features: Vec<f32>,
        views: &[usize],
        dim: usize,
        heading: f32,
        elevation: f32,
        candidates: Vec<Candidate>,
    ) -> Self {
        debug_assert_eq!(features.len(), views.len() * dim);
        let mut slot = [NOT_HELD; VIEWS];
        for (i, &v) in views.iter().enumerate() {
            slot[v] = i as u8;
        }
        debug_assert!(candidates.iter().all(|c| slot[c.view_index] != NOT_HELD));
        Self {
            features,
            slot,
            dim,
            heading,
            elevation,
            candidates,
        }
    }

    /// The features held, view after view: the whole panorama (36 x D) of an observation sent
    /// by value, the candidates' views of one sent by reference.
    pub fn features(&self) -> &[f32] {
        &self.features
    }

    /// The D features of view `view` (a candidate's `view_index`); empty for a view the
    /// observation does not hold (by reference, a view no candidate lies in).
    pub fn view(&self, view: usize) -> &[f32] {
        match self.slot.get(view) {
            Some(&s) if s != NOT_HELD => {
                let (d, s) = (self.dim, s as usize);
                &self.features[s * d..(s + 1) * d]
            }
            _ => &[],
        }
    }

    /// The agent's heading, radians.
    pub fn heading(&self) -> f32 {
        self.heading
    }

    /// The agent's elevation, radians.
    pub fn elevation(&self) -> f32 {
        self.elevation
    }

    /// The candidates, in the request's order.
    pub fn candidates(&self) -> &[Candidate] {
        &self.candidates
    }

    /// Probability mass per view: the sum of the candidates' probabilities in each view
    /// (STOP, the last probability, belongs to no view).
    pub fn view_probabilities(&self, probabilities: &[f32]) -> Vec<f32> {
        let mut views = vec![0.0f32; VIEWS];
        for (c, p) in self.candidates.iter().zip(probabilities) {
            views[c.view_index] += p;
        }
        views
    }
}

/// One step for the compute engine.
pub struct StepJob<I> {
    /// The episode (two jobs of one episode never share a batch).
    pub episode_id: String,
    /// The encoded instruction.
    pub instruction: Arc<I>,
    /// s_t.
    pub state: Vec<f32>,
    /// What the agent sees (shared, so a redone step needs no copy).
    pub observation: Arc<Observation>,
}

/// The model's answer for one step.
#[derive(Debug, Clone, PartialEq)]
pub struct StepResult {
    /// Candidates then STOP.
    pub probabilities: Vec<f32>,
    /// s_{t+1}.
    pub state: Vec<f32>,
    /// One weight per instruction token.
    pub language_attention: Vec<f32>,
}

/// An encoded instruction ready to become a session.
#[derive(Debug)]
pub struct Encoded<I> {
    /// The cached language pass.
    pub instruction: Arc<I>,
    /// s_0.
    pub initial_state: Vec<f32>,
    /// Bytes the cache holds (the session memory budget counts them).
    pub memory_bytes: usize,
}

/// Index of the most probable entry (the first one on ties).
pub fn argmax(probabilities: &[f32]) -> usize {
    let mut best = 0;
    for (i, &p) in probabilities.iter().enumerate() {
        if p > probabilities[best] {
            best = i;
        }
    }
    best
}

/// The reply to step number `step` of `episode_id` (without a resume token), from the
/// model's answer to `observation`.
pub fn reply(
    episode_id: &str,
    step: u32,
    observation: &Observation,
    result: &StepResult,
    return_attention: bool,
) -> Result<StepResponse> {
    let candidates = observation.candidates();
    if result.probabilities.len() != candidates.len() + 1 {
        return Err(ServiceError::Internal(format!(
            "the model returned {} probabilities for {} candidates + STOP",
            result.probabilities.len(),
            candidates.len()
        )));
    }
    let action = argmax(&result.probabilities);
    Ok(StepResponse {
        episode_id: episode_id.to_string(),
        view_probabilities: observation.view_probabilities(&result.probabilities),
        probabilities: result.probabilities.clone(),
        action: action as u32,
        step,
        language_attention: if return_attention {
            result.language_attention.clone()
        } else {
            Vec::new()
        },
        action_viewpoint_id: candidates
            .get(action)
            .map(|c| c.viewpoint_id.clone())
            .unwrap_or_default(),
        stop: action == candidates.len(),
        resume_token: Vec::new(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn candidate(view_index: usize) -> Candidate {
        Candidate {
            view_index,
            heading: 0.0,
            elevation: 0.0,
            viewpoint_id: format!("vp{view_index}"),
        }
    }

    #[test]
    fn per_view_sums_by_hand() {
        // Two candidates in view 3 (0.2 + 0.3), one in view 20 (0.1); STOP 0.4 in no view.
        let obs = Observation::from_checked(
            vec![],
            0.0,
            0.0,
            vec![candidate(3), candidate(20), candidate(3)],
        );
        let views = obs.view_probabilities(&[0.2, 0.1, 0.3, 0.4]);
        assert_eq!(views.len(), 36);
        assert!((views[3] - 0.5).abs() < 1e-7);
        assert!((views[20] - 0.1).abs() < 1e-7);
        assert!((views.iter().sum::<f32>() - 0.6).abs() < 1e-6);
        assert_eq!(argmax(&[0.2, 0.1, 0.3, 0.4]), 3);
        assert_eq!(argmax(&[0.5, 0.5]), 0);
        assert_eq!(argmax(&[1.0]), 0);
    }

    #[test]
    fn the_reply_names_the_chosen_viewpoint_and_stop() {
        let obs = Observation::from_checked(vec![], 0.0, 0.0, vec![candidate(1), candidate(2)]);
        let result = StepResult {
            probabilities: vec![0.1, 0.7, 0.2],
            state: vec![],
            language_attention: vec![0.5],
        };
        let r = reply("e", 3, &obs, &result, false).unwrap();
        assert_eq!((r.action, r.stop, r.step), (1, false, 3));
        assert_eq!(r.action_viewpoint_id, "vp2");
        assert!(r.language_attention.is_empty());
        let stop = StepResult {
            probabilities: vec![0.1, 0.1, 0.8],
            ..result
        };
        let r = reply("e", 3, &obs, &stop, true).unwrap();
        assert!(r.stop && r.action_viewpoint_id.is_empty());
        assert_eq!(r.language_attention, vec![0.5]);
        let short = StepResult {
            probabilities: vec![1.0],
            state: vec![],
            language_attention: vec![],
        };
        assert!(matches!(
            reply("e", 1, &obs, &short, false),
            Err(ServiceError::Internal(_))
        ));
    }
}
