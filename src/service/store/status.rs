//! The states of a job and of a mesh, as the store keeps them (lower-case text in a `status`
//! column) and as the API shows them.

use serde::{Deserialize, Serialize};

/// A job's state. `queued` → `running` → one of the three ends; a running job goes back to
/// `queued` when its server shuts down or loses its lease, and a queued one can be cancelled at once.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum JobStatus {
    Queued,
    Running,
    Succeeded,
    Failed,
    Cancelled,
}

impl JobStatus {
    pub const ALL: [JobStatus; 5] = [
        JobStatus::Queued,
        JobStatus::Running,
        JobStatus::Succeeded,
        JobStatus::Failed,
        JobStatus::Cancelled,
    ];

    /// The name in the store and the API.
    pub fn as_str(self) -> &'static str {
        match self {
            JobStatus::Queued => "queued",
            JobStatus::Running => "running",
            JobStatus::Succeeded => "succeeded",
            JobStatus::Failed => "failed",
            JobStatus::Cancelled => "cancelled",
        }
    }

    pub fn parse(s: &str) -> Option<JobStatus> {
        JobStatus::ALL.into_iter().find(|x| x.as_str() == s)
    }

    /// Succeeded, failed or cancelled: nothing changes the job any more.
    pub fn has_ended(self) -> bool {
        !self.is_active()
    }

    /// Queued or running.
    pub fn is_active(self) -> bool {
        matches!(self, JobStatus::Queued | JobStatus::Running)
    }
}

/// A mesh's state: `preprocessing` until its shape is stored (`ready`) or the preprocessing fails
/// (`failed`; uploading the same file again preprocesses it again).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum MeshStatus {
    Preprocessing,
    Ready,
    Failed,
}

impl MeshStatus {
    pub const ALL: [MeshStatus; 3] = [
        MeshStatus::Preprocessing,
        MeshStatus::Ready,
        MeshStatus::Failed,
    ];

    /// The name in the store and the API.
    pub fn as_str(self) -> &'static str {
        match self {
            MeshStatus::Preprocessing => "preprocessing",
            MeshStatus::Ready => "ready",
            MeshStatus::Failed => "failed",
        }
    }

    pub fn parse(s: &str) -> Option<MeshStatus> {
        MeshStatus::ALL.into_iter().find(|x| x.as_str() == s)
    }
}

impl std::fmt::Display for JobStatus {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::fmt::Display for MeshStatus {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_through_text_and_json() {
        for s in JobStatus::ALL {
            assert_eq!(JobStatus::parse(s.as_str()), Some(s));
            assert_eq!(serde_json::to_value(s).unwrap(), s.as_str());
        }
        for s in MeshStatus::ALL {
            assert_eq!(MeshStatus::parse(s.as_str()), Some(s));
            assert_eq!(serde_json::to_value(s).unwrap(), s.as_str());
        }
        assert_eq!(JobStatus::parse("done"), None);
        assert_eq!(MeshStatus::parse("Ready"), None);
        let ended: Vec<_> = JobStatus::ALL
            .into_iter()
            .filter(|s| s.has_ended())
            .collect();
        assert_eq!(
            ended,
            [
                JobStatus::Succeeded,
                JobStatus::Failed,
                JobStatus::Cancelled
            ]
        );
    }
}
