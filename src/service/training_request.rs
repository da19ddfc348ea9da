//! The body of `POST /v1/training-jobs` and its checks: what the route validates and the job runner
//! turns into a training plan (beneath both, so neither depends on the other).

use crate::service::state::valid_id;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Loss {
    Heat,
    Geodesic,
    Supervised,
}

/// Where the ground truth of a supervised job comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum GroundTruth {
    /// Vertex i is the same body point on every listed mesh (meshes in vertex-to-vertex
    /// correspondence by index, like registrations of one template, e.g. FAUST's): as
    /// `heatcorr train --gt identity`.
    Identity,
}

/// One step of the heat-decay schedule: from `from_iteration` on, the heat kernel time is `t`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScheduleStep {
    pub from_iteration: u64,
    pub t: f64,
}

fn default_loss() -> Loss {
    Loss::Heat
}
fn default_schedule() -> Vec<ScheduleStep> {
    vec![ScheduleStep {
        from_iteration: 0,
        t: 0.1,
    }]
}
fn default_vps() -> usize {
    1500
}
fn default_lr() -> f64 {
    1e-3
}

/// The body of `POST /v1/training-jobs`.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainingRequest {
    pub meshes: Vec<String>,
    #[serde(default = "default_loss")]
    pub loss: Loss,
    pub iterations: u64,
    #[serde(default = "default_schedule")]
    pub schedule: Vec<ScheduleStep>,
    #[serde(default = "default_vps")]
    pub vertices_per_step: usize,
    #[serde(default = "default_lr")]
    pub learning_rate: f64,
    #[serde(default)]
    pub seed: u64,
    #[serde(default)]
    pub base_model: Option<String>,
    /// Name for the resulting model (default: derived from the job id).
    #[serde(default)]
    pub name: Option<String>,
    /// The ground truth of loss `supervised` (required there, refused with the other losses).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ground_truth: Option<GroundTruth>,
    /// Weight of the orientation-aware term (`heatcorr train --orientation`; 0: the paper's objective).
    #[serde(default)]
    pub orientation_weight: f64,
    /// Weight of the orientation-aware term inside the functional-map solve (`heatcorr train
    /// --fmap-orientation`); absent: the base model's (0 from scratch).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fmap_orientation_weight: Option<f64>,
}

pub const MAX_ITERATIONS: u64 = 10_000_000;

impl TrainingRequest {
    /// Checks that need no database: the schedule, ranges.
    pub fn validate(&self) -> Result<(), String> {
        if self.meshes.len() < 2 {
            return Err("training needs at least two meshes".into());
        }
        if self.iterations == 0 || self.iterations > MAX_ITERATIONS {
            return Err(format!("iterations must be between 1 and {MAX_ITERATIONS}"));
        }
        if self.schedule.is_empty() {
            return Err("the schedule needs at least one step".into());
        }
        if self.schedule[0].from_iteration != 0 {
            return Err("the first schedule step must start at from_iteration 0".into());
        }
        for w in self.schedule.windows(2) {
            if w[1].from_iteration <= w[0].from_iteration {
                return Err("schedule steps must have strictly increasing from_iteration".into());
            }
        }
        for s in &self.schedule {
            if !(s.t.is_finite() && s.t > 0.0) {
                return Err(format!(
                    "schedule t must be a positive number (got {})",
                    s.t
                ));
            }
            if s.from_iteration >= self.iterations {
                return Err(format!(
                    "schedule step from_iteration {} is not below iterations {}",
                    s.from_iteration, self.iterations
                ));
            }
        }
        if self.vertices_per_step < 3 {
            return Err("vertices_per_step must be at least 3".into());
        }
        if !(self.learning_rate.is_finite()
            && self.learning_rate > 0.0
            && self.learning_rate <= 1.0)
        {
            return Err("learning_rate must be in (0, 1]".into());
        }
        match (self.loss, self.ground_truth) {
            (Loss::Supervised, None) => {
                return Err(
                    "loss 'supervised' needs \"ground_truth\": \"identity\" (vertex i the same body point on every mesh, e.g. registrations of one template); uploaded meshes carry no other ground truth".into(),
                )
            }
            (Loss::Heat | Loss::Geodesic, Some(_)) => {
                return Err("ground_truth is only used by loss 'supervised'".into())
            }
            _ => {}
        }
        if !(self.orientation_weight.is_finite() && self.orientation_weight >= 0.0) {
            return Err("orientation_weight must be a finite number >= 0".into());
        }
        if let Some(w) = self.fmap_orientation_weight {
            let max = crate::service::engine::MAX_FMAP_ORIENTATION;
            if !(0.0..=max).contains(&w) {
                return Err(format!(
                    "fmap_orientation_weight must be a number from 0 to {max} (got {w})"
                ));
            }
        }
        if let Some(n) = &self.name {
            if !valid_id(n) {
                return Err(
                    "name must be 1-128 characters of [A-Za-z0-9_.-], not starting with '.'".into(),
                );
            }
        }
        Ok(())
    }
}

/// The heat time of the schedule at `iteration` (the last step at or before it).
pub fn schedule_t(schedule: &[ScheduleStep], iteration: u64) -> Option<f64> {
    schedule
        .iter()
        .take_while(|s| s.from_iteration <= iteration)
        .last()
        .map(|s| s.t)
}
