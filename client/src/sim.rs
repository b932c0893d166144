//! The client-side simulator: holds the navigation graphs and the panorama features, builds
//! each observation (features of the 36 views, the agent's heading and elevation, the
//! navigable candidates) and applies the action the server chose.

use std::path::Path;
use std::sync::Arc;

use vln_api::{Candidate as WireCandidate, Observation, ViewpointRef};
use vln_env::{
    candidates, Candidate, Connectivity, Episode, FeatureSource, FeatureStore, ScanGraph,
    TrajectoryEntry,
};

use crate::error::{ClientError, Result};

/// The world an agent walks in: graphs plus features.
#[derive(Clone)]
pub struct World {
    /// Navigation graphs of every scan.
    pub connectivity: Arc<Connectivity>,
    /// Panorama features (36 x D per viewpoint).
    pub features: Arc<dyn FeatureSource>,
}

impl World {
    /// Loads the graphs of `connectivity_dir` and the feature store at `features`.
    pub fn open(connectivity_dir: &Path, features: &Path) -> Result<Self> {
        let connectivity = Connectivity::load_dir(connectivity_dir)?;
        let store = FeatureStore::open(features)?;
        Ok(Self {
            connectivity: Arc::new(connectivity),
            features: Arc::new(store),
        })
    }

    /// D: floats per view.
    pub fn dim(&self) -> usize {
        self.features.dim()
    }
}

/// How an observation carries the panorama.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ObservationForm {
    /// The 36 x D features in `Observation.features` (any server).
    #[default]
    ByValue,
    /// Only the viewpoint (`Observation.viewpoint`): the server reads the features from its
    /// own copy of the store (`vln-server --features`).
    ByReference,
}

impl ObservationForm {
    /// `ByReference` when `by_reference`, else `ByValue` (the `--by-reference` flags).
    pub fn from_flag(by_reference: bool) -> Self {
        if by_reference {
            Self::ByReference
        } else {
            Self::ByValue
        }
    }
}

/// One agent walking one episode.
pub struct Walker {
    form: ObservationForm,
    graph: ScanGraphRef,
    features: Arc<dyn FeatureSource>,
    scan: String,
    at: usize,
    heading: f64,
    elevation: f64,
    candidates: Vec<Candidate>,
    trajectory: Vec<(String, f64, f64)>,
    stopped: bool,
}

/// A graph kept alive by its connectivity.
struct ScanGraphRef {
    connectivity: Arc<Connectivity>,
    scan: String,
}

impl ScanGraphRef {
    fn get(&self) -> &ScanGraph {
        // Checked at construction; the connectivity is immutable.
        self.connectivity
            .get(&self.scan)
            .expect("scan checked when the walker was created")
    }
}

/// Absolute heading in [0, 2pi).
fn wrap(h: f64) -> f64 {
    h.rem_euclid(std::f64::consts::TAU)
}

impl Walker {
    /// Places an agent at the episode's start with its initial heading.
    pub fn start(world: &World, episode: &Episode) -> Result<Self> {
        let graph = world.connectivity.get(&episode.scan)?;
        let at = graph.index_of(episode.start()).ok_or_else(|| {
            ClientError::Invalid(format!(
                "episode {}: start viewpoint {} is not in scan {}",
                episode.instr_id,
                episode.start(),
                episode.scan
            ))
        })?;
        let heading = wrap(episode.heading);
        Ok(Self {
            form: ObservationForm::ByValue,
            graph: ScanGraphRef {
                connectivity: world.connectivity.clone(),
                scan: episode.scan.clone(),
            },
            features: world.features.clone(),
            scan: episode.scan.clone(),
            at,
            heading,
            elevation: 0.0,
            candidates: Vec::new(),
            trajectory: vec![(episode.start().to_string(), heading, 0.0)],
            stopped: false,
        })
    }

    /// Sends later observations in `form` (by value from the start).
    pub fn set_form(&mut self, form: ObservationForm) {
        self.form = form;
    }

    /// The current viewpoint id.
    pub fn viewpoint(&self) -> &str {
        &self.graph.get().viewpoint(self.at).id
    }

    /// True once STOP was chosen.
    pub fn stopped(&self) -> bool {
        self.stopped
    }

    /// The candidates of the last observation.
    pub fn candidates(&self) -> &[Candidate] {
        &self.candidates
    }

    /// What the agent sees now, in the walker's [`ObservationForm`] (also remembers the
    /// candidates for [`Walker::apply`]).
    pub fn observation(&mut self) -> Result<Observation> {
        let graph = self.graph.get();
        self.candidates = candidates(graph, self.at, self.heading);
        let id = &graph.viewpoint(self.at).id;
        let (features, viewpoint) = match self.form {
            ObservationForm::ByValue => (
                self.features.view_features(&self.scan, id)?.into_owned(),
                None,
            ),
            ObservationForm::ByReference => (
                Vec::new(),
                Some(ViewpointRef {
                    scan: self.scan.clone(),
                    viewpoint_id: id.clone(),
                }),
            ),
        };
        Ok(Observation {
            features,
            heading: self.heading as f32,
            elevation: self.elevation as f32,
            candidates: self
                .candidates
                .iter()
                .map(|c| WireCandidate {
                    view_index: c.view_index as u32,
                    heading: c.heading as f32,
                    elevation: c.elevation as f32,
                    viewpoint_id: c.viewpoint_id.clone(),
                })
                .collect(),
            viewpoint,
        })
    }

    /// Applies the server's action for the last observation: move to that candidate (facing
    /// it), or STOP when `action` equals the number of candidates. Returns true on STOP.
    pub fn apply(&mut self, action: usize) -> Result<bool> {
        if self.stopped {
            return Err(ClientError::Invalid("the agent has already stopped".into()));
        }
        if action == self.candidates.len() {
            self.stopped = true;
            return Ok(true);
        }
        let c = self.candidates.get(action).ok_or_else(|| {
            ClientError::Invalid(format!(
                "action {action} is out of range: {} candidates + STOP",
                self.candidates.len()
            ))
        })?;
        self.heading = wrap(self.heading + c.heading);
        self.elevation = 0.0;
        self.at = c.viewpoint;
        self.trajectory
            .push((c.viewpoint_id.clone(), self.heading, self.elevation));
        Ok(false)
    }

    /// The walked trajectory, in R2R submission form.
    pub fn entry(&self, instr_id: &str) -> TrajectoryEntry {
        TrajectoryEntry {
            instr_id: instr_id.to_string(),
            trajectory: self.trajectory.clone(),
        }
    }
}
