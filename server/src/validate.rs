//! Input validation for the service, and the one conversion of a request into the step's
//! domain types ([`crate::step`]): every malformed request is rejected here, before it touches
//! a session, with a message naming the field and what was expected. Nothing downstream
//! checks the values again.

use tonic::metadata::MetadataMap;

use crate::error::{Result, ServiceError};
use crate::features::ViewpointFeatures;
use crate::step::{Candidate, Observation};

pub use crate::step::VIEWS;

/// Most candidates per observation (a real panorama has at most a few dozen).
pub const MAX_CANDIDATES: usize = 256;

/// The episode id of the `x-episode-id` header, if present.
pub fn header_episode_id(metadata: &MetadataMap) -> Result<Option<String>> {
    match metadata.get(vln_api::EPISODE_ID_HEADER) {
        None => Ok(None),
        Some(v) => v
            .to_str()
            .map(|s| Some(s.trim().to_string()).filter(|s| !s.is_empty()))
            .map_err(|_| {
                ServiceError::invalid(vln_api::EPISODE_ID_HEADER, "expected printable ASCII")
            }),
    }
}

/// Combines the header's and the body's episode id: they must agree when both are given.
/// `None` when neither is.
pub fn resolve_episode_id(header: Option<&str>, body: &str) -> Result<Option<String>> {
    let body = body.trim();
    match (header, body.is_empty()) {
        (Some(h), false) if h != body => Err(ServiceError::invalid(
            "episode_id",
            format!(
                "the body says {body:?} but the {} header says {h:?}; they must agree",
                vln_api::EPISODE_ID_HEADER
            ),
        )),
        (Some(h), _) => Ok(Some(h.to_string())),
        (None, false) => Ok(Some(body.to_string())),
        (None, true) => Ok(None),
    }
}

/// Like [`resolve_episode_id`], for calls on an existing episode (one id is required).
pub fn require_episode_id(header: Option<&str>, body: &str) -> Result<String> {
    resolve_episode_id(header, body)?.ok_or_else(|| {
        ServiceError::invalid(
            "episode_id",
            format!(
                "required, in the body or the {} header",
                vln_api::EPISODE_ID_HEADER
            ),
        )
    })
}

/// The episode a Step is for: the request's (body or header, which must agree), or on an
/// Episode stream the stream's, which the request may repeat but not contradict.
pub fn step_episode_id(header: Option<&str>, body: &str, stream: Option<&str>) -> Result<String> {
    let Some(id) = stream else {
        return require_episode_id(header, body);
    };
    if let Some(other) = resolve_episode_id(header, body)?.filter(|b| b != id) {
        return Err(ServiceError::invalid(
            "step.episode_id",
            format!(
                "this stream's episode is {id:?}, got {other:?}; leave it empty or send the same id"
            ),
        ));
    }
    Ok(id.to_string())
}

/// How a new episode gives its instruction.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum InstructionInput<'a> {
    /// Text, tokenized by the server.
    Text(&'a str),
    /// Token ids, `[CLS] .. [SEP]` (checked against the model by the backend).
    Ids(&'a [u32]),
}

/// The instruction of a StartEpisode: text or token ids, exactly one.
pub fn instruction<'a>(text: &'a str, ids: &'a [u32]) -> Result<InstructionInput<'a>> {
    match (text.is_empty(), ids.is_empty()) {
        (false, true) => Ok(InstructionInput::Text(text)),
        (true, false) => Ok(InstructionInput::Ids(ids)),
        (false, false) => Err(ServiceError::invalid(
            "instruction",
            "set either instruction or token_ids, not both",
        )),
        (true, true) => Err(ServiceError::invalid(
            "instruction",
            "expected the instruction text (or token_ids), got an empty instruction",
        )),
    }
}

fn finite(field: &str, v: f32) -> Result<()> {
    if v.is_finite() {
        Ok(())
    } else {
        Err(ServiceError::invalid(
            field,
            format!("expected a finite number of radians, got {v}"),
        ))
    }
}

/// Checks the features of a by-value observation: 36 x D finite floats.
fn by_value(features: Vec<f32>, dim: usize) -> Result<Vec<f32>> {
    let expected = VIEWS * dim;
    if features.len() != expected {
        return Err(ServiceError::invalid(
            "observation.features",
            format!(
                "expected {expected} floats ({VIEWS} x {dim}), got {}",
                features.len()
            ),
        ));
    }
    if let Some(i) = vln_model::navigator::first_non_finite(&features) {
        let v = features[i];
        return Err(ServiceError::invalid(
            format!("observation.features[{i}]"),
            format!(
                "expected finite numbers, got {v} (view {}, element {})",
                i / dim.max(1),
                i % dim.max(1)
            ),
        ));
    }
    Ok(features)
}

/// What an observation's features are: its own (by value, checked here), or those of the
/// views `views` of its `viewpoint`, read from the server's feature store (by reference).
/// Exactly one must be set.
enum Panorama {
    /// The whole 36 x D panorama the request carried.
    Whole(Vec<f32>),
    /// The candidates' views, in `views` order.
    Views(Vec<f32>),
}

fn panorama(
    features: Vec<f32>,
    viewpoint: Option<vln_api::ViewpointRef>,
    dim: usize,
    store: Option<&ViewpointFeatures>,
    views: &[usize],
) -> Result<Panorama> {
    match (features.is_empty(), viewpoint) {
        (false, None) => by_value(features, dim).map(Panorama::Whole),
        (true, None) => Err(ServiceError::invalid(
            "observation",
            format!(
                "set observation.features ({} floats, {VIEWS} x {dim}) or \
                 observation.viewpoint (a viewpoint of the server's feature store), got neither",
                VIEWS * dim
            ),
        )),
        (false, Some(viewpoint)) => Err(ServiceError::invalid(
            "observation",
            format!(
                "set observation.features or observation.viewpoint, not both (got {} floats and \
                 viewpoint {:?} of scan {:?})",
                features.len(),
                viewpoint.viewpoint_id,
                viewpoint.scan
            ),
        )),
        (true, Some(viewpoint)) => {
            let features = store
                .ok_or_else(|| ServiceError::Incompatible {
                    field: crate::features::FIELD.into(),
                    message: "this server has no feature store (start it with --features FILE; \
                              GetModelInfo.serves_viewpoint_features tells); send \
                              observation.features instead"
                        .into(),
                })?
                .read_views(&viewpoint, views)?;
            // Checked for non-finite values by the store on the row's first read (INTERNAL:
            // a damaged store is the server's fault); the model is not asked to check again.
            Ok(Panorama::Views(features))
        }
    }
}

/// Checks an observation for a model with `dim` floats per view and converts it into the
/// step's [`Observation`]; a by-reference observation takes its candidates' views from `store`
/// (the server's `--features`, if any).
pub fn observation(
    obs: Option<vln_api::Observation>,
    dim: usize,
    store: Option<&ViewpointFeatures>,
) -> Result<Observation> {
    let mut obs = obs.ok_or_else(|| {
        ServiceError::invalid(
            "observation",
            "required: the features (or a viewpoint), heading, elevation and candidates",
        )
    })?;
    finite("observation.heading", obs.heading)?;
    finite("observation.elevation", obs.elevation)?;
    if obs.candidates.len() > MAX_CANDIDATES {
        return Err(ServiceError::invalid(
            "observation.candidates",
            format!(
                "expected at most {MAX_CANDIDATES} candidates, got {}",
                obs.candidates.len()
            ),
        ));
    }
    let mut candidates = Vec::with_capacity(obs.candidates.len());
    // The distinct views the candidates lie in, in order of first appearance.
    let mut views: Vec<usize> = Vec::new();
    for (i, c) in std::mem::take(&mut obs.candidates).into_iter().enumerate() {
        if c.view_index as usize >= VIEWS {
            return Err(ServiceError::invalid(
                format!("observation.candidates[{i}].view_index"),
                format!("expected 0..{VIEWS}, got {}", c.view_index),
            ));
        }
        finite(&format!("observation.candidates[{i}].heading"), c.heading)?;
        finite(
            &format!("observation.candidates[{i}].elevation"),
            c.elevation,
        )?;
        let view = c.view_index as usize;
        if !views.contains(&view) {
            views.push(view);
        }
        candidates.push(Candidate {
            view_index: view,
            heading: c.heading,
            elevation: c.elevation,
            viewpoint_id: c.viewpoint_id,
        });
    }
    let panorama = panorama(
        std::mem::take(&mut obs.features),
        obs.viewpoint.take(),
        dim,
        store,
        &views,
    )?;
    Ok(match panorama {
        Panorama::Whole(features) => {
            Observation::from_checked(features, obs.heading, obs.elevation, candidates)
        }
        Panorama::Views(features) => Observation::from_checked_views(
            features,
            &views,
            dim,
            obs.heading,
            obs.elevation,
            candidates,
        ),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn obs(dim: usize) -> vln_api::Observation {
        vln_api::Observation {
            features: vec![0.5; VIEWS * dim],
            heading: 0.1,
            elevation: 0.0,
            candidates: vec![vln_api::Candidate {
                view_index: 13,
                heading: 0.2,
                elevation: 0.0,
                viewpoint_id: "vp".into(),
            }],
            viewpoint: None,
        }
    }

    fn field_of(e: ServiceError) -> String {
        match e {
            ServiceError::InvalidArgument { field, .. } => field,
            other => panic!("expected InvalidArgument, got {other:?}"),
        }
    }

    #[test]
    fn by_reference_holds_just_the_candidates_views_of_the_stored_panorama() {
        use vln_env::{FeatureStoreWriter, StorePrecision};
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("f.store");
        let dim = 4;
        let whole: Vec<f32> = (0..VIEWS * dim).map(|i| i as f32 * 0.5).collect();
        let mut w = FeatureStoreWriter::create(&path, dim, StorePrecision::F16).unwrap();
        w.add("scan", "vp", &whole).unwrap();
        w.finish().unwrap();
        let store = ViewpointFeatures::open(&path, dim).unwrap();
        let candidate = |view_index: u32| vln_api::Candidate {
            view_index,
            heading: 0.2,
            elevation: 0.0,
            viewpoint_id: format!("to{view_index}"),
        };
        let request = vln_api::Observation {
            features: vec![],
            candidates: vec![candidate(20), candidate(3), candidate(20)],
            viewpoint: Some(vln_api::ViewpointRef {
                scan: "scan".into(),
                viewpoint_id: "vp".into(),
            }),
            ..obs(dim)
        };
        for _ in 0..2 {
            let o = observation(Some(request.clone()), dim, Some(&store)).unwrap();
            assert_eq!(o.features().len(), 2 * dim, "two distinct views held");
            assert_eq!(o.view(20), &whole[20 * dim..21 * dim]);
            assert_eq!(o.view(3), &whole[3 * dim..4 * dim]);
            assert!(o.view(5).is_empty(), "no candidate lies in view 5");
            assert_eq!(o.candidates().len(), 3);
        }
        // by value, every view is held
        let o = observation(Some(obs(dim)), dim, Some(&store)).unwrap();
        assert_eq!(o.features().len(), VIEWS * dim);
        assert_eq!(o.view(5), &[0.5; 4]);
    }

    #[test]
    fn accepts_a_good_observation() {
        let o = observation(Some(obs(4)), 4, None).unwrap();
        assert_eq!(o.candidates()[0].view_index, 13);
        assert_eq!(o.candidates()[0].viewpoint_id, "vp");
        assert_eq!(o.view(13), &[0.5; 4]);
    }

    #[test]
    fn names_each_bad_field() {
        assert_eq!(
            field_of(observation(None, 4, None).unwrap_err()),
            "observation"
        );
        let mut o = obs(4);
        o.features.pop();
        let e = observation(Some(o), 4, None).unwrap_err();
        assert_eq!(
            e.to_string(),
            "observation.features: expected 144 floats (36 x 4), got 143"
        );
        let mut o = obs(4);
        o.features[9] = f32::NAN;
        assert_eq!(
            field_of(observation(Some(o), 4, None).unwrap_err()),
            "observation.features[9]"
        );
        let mut o = obs(4);
        o.heading = f32::INFINITY;
        assert_eq!(
            field_of(observation(Some(o), 4, None).unwrap_err()),
            "observation.heading"
        );
        let mut o = obs(4);
        o.elevation = f32::NAN;
        assert_eq!(
            field_of(observation(Some(o), 4, None).unwrap_err()),
            "observation.elevation"
        );
        let mut o = obs(4);
        o.candidates[0].view_index = 36;
        assert_eq!(
            field_of(observation(Some(o), 4, None).unwrap_err()),
            "observation.candidates[0].view_index"
        );
        let mut o = obs(4);
        o.candidates[0].heading = f32::NAN;
        assert_eq!(
            field_of(observation(Some(o), 4, None).unwrap_err()),
            "observation.candidates[0].heading"
        );
    }

    #[test]
    fn features_and_viewpoint_exactly_one() {
        let at = Some(vln_api::ViewpointRef {
            scan: "s".into(),
            viewpoint_id: "v".into(),
        });
        let mut both = obs(4);
        both.viewpoint = at.clone();
        let e = observation(Some(both), 4, None).unwrap_err();
        assert_eq!(field_of(e.clone()), "observation");
        assert!(
            e.to_string()
                .contains("observation.features or observation.viewpoint, not both"),
            "{e}"
        );
        let mut neither = obs(4);
        neither.features.clear();
        let e = observation(Some(neither), 4, None).unwrap_err();
        assert!(e.to_string().contains("observation.viewpoint"), "{e}");
        assert!(e.to_string().ends_with("got neither"), "{e}");
        // By reference on a server without a feature store.
        let mut by_ref = obs(4);
        by_ref.features.clear();
        by_ref.viewpoint = at;
        let e = observation(Some(by_ref), 4, None).unwrap_err();
        assert_eq!(crate::status::code(&e), tonic::Code::FailedPrecondition);
        assert!(
            e.to_string()
                .starts_with("observation.viewpoint: this server has no feature store"),
            "{e}"
        );
    }

    #[test]
    fn zero_candidates_is_valid() {
        let mut o = obs(2);
        o.candidates.clear();
        assert!(observation(Some(o), 2, None)
            .unwrap()
            .candidates()
            .is_empty());
    }

    #[test]
    fn header_and_body_must_agree() {
        assert_eq!(
            resolve_episode_id(Some("a"), "a").unwrap(),
            Some("a".into())
        );
        assert_eq!(resolve_episode_id(Some("a"), "").unwrap(), Some("a".into()));
        assert_eq!(resolve_episode_id(None, "b").unwrap(), Some("b".into()));
        assert_eq!(resolve_episode_id(None, "").unwrap(), None);
        assert!(resolve_episode_id(Some("a"), "b")
            .unwrap_err()
            .to_string()
            .contains("must agree"));
        assert!(require_episode_id(None, " ").is_err());
        assert_eq!(step_episode_id(None, "", Some("s")).unwrap(), "s");
        assert_eq!(step_episode_id(Some("s"), "s", Some("s")).unwrap(), "s");
        assert_eq!(
            field_of(step_episode_id(None, "t", Some("s")).unwrap_err()),
            "step.episode_id"
        );
        assert!(step_episode_id(None, "", None).is_err());
    }

    #[test]
    fn an_instruction_is_text_or_ids() {
        assert_eq!(
            instruction("go", &[]).unwrap(),
            InstructionInput::Text("go")
        );
        assert_eq!(instruction("", &[1]).unwrap(), InstructionInput::Ids(&[1]));
        assert!(instruction("go", &[1]).is_err());
        assert!(instruction("", &[]).is_err());
    }
}
