//! Heat-decay curriculum (Aygün et al. 2020, sec. 4.3): train with a large diffusion time t, then
//! switch to smaller t after given iterations. Times are defined on unit-area shapes.

use super::FmNetError;
use serde::{Deserialize, Serialize};

/// A piecewise-constant schedule: `(from_iteration, t)` pairs, the first from iteration 0, strictly
/// increasing iterations, finite positive t.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct HeatSchedule {
    steps: Vec<(usize, f64)>,
}

impl HeatSchedule {
    pub fn new(steps: Vec<(usize, f64)>) -> Result<Self, FmNetError> {
        let err = |m: String| Err(FmNetError::Schedule(m));
        if steps.is_empty() {
            return err("empty schedule".into());
        }
        if steps[0].0 != 0 {
            return err(format!(
                "the first entry must start at iteration 0, not {}",
                steps[0].0
            ));
        }
        for w in steps.windows(2) {
            if w[1].0 <= w[0].0 {
                return err(format!(
                    "iterations must increase strictly ({} then {})",
                    w[0].0, w[1].0
                ));
            }
        }
        if let Some((i, t)) = steps.iter().find(|(_, t)| !(t.is_finite() && *t > 0.0)) {
            return err(format!(
                "t must be positive and finite (t = {t} at iteration {i})"
            ));
        }
        Ok(Self { steps })
    }

    /// A single t for all iterations.
    pub fn constant(t: f64) -> Result<Self, FmNetError> {
        Self::new(vec![(0, t)])
    }

    /// Parses `"0:T1,N:T2,..."`, e.g. `"0:0.1,5000:0.01"`.
    pub fn parse(s: &str) -> Result<Self, FmNetError> {
        let mut steps = Vec::new();
        for part in s.split(',').map(str::trim).filter(|p| !p.is_empty()) {
            let (i, t) = part
                .split_once(':')
                .ok_or_else(|| FmNetError::Schedule(format!("'{part}' is not ITERATION:T")))?;
            let i: usize = i
                .trim()
                .parse()
                .map_err(|_| FmNetError::Schedule(format!("bad iteration in '{part}'")))?;
            let t: f64 = t
                .trim()
                .parse()
                .map_err(|_| FmNetError::Schedule(format!("bad t in '{part}'")))?;
            steps.push((i, t));
        }
        Self::new(steps)
    }

    pub fn steps(&self) -> &[(usize, f64)] {
        &self.steps
    }

    /// The t in force at `iteration`.
    pub fn t_at(&self, iteration: usize) -> f64 {
        self.steps
            .iter()
            .rev()
            .find(|(i, _)| *i <= iteration)
            .map(|s| s.1)
            .unwrap_or(self.steps[0].1)
    }

    /// The first t (used for the validation loss).
    pub fn first_t(&self) -> f64 {
        self.steps[0].1
    }

    /// Whether `iteration` is where a new t starts.
    pub fn is_switch(&self, iteration: usize) -> bool {
        self.steps.iter().any(|(i, _)| *i == iteration)
    }
}

impl std::fmt::Display for HeatSchedule {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let s: Vec<String> = self.steps.iter().map(|(i, t)| format!("{i}:{t}")).collect();
        write!(f, "{}", s.join(","))
    }
}

/// The count of modes with lambda t < 1, logged at every switch of t (one definition, in spectral).
pub use crate::spectral::heat::k_eff;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parse_validate_and_lookup() {
        let s = HeatSchedule::parse("0:0.1, 5000:0.01,8000:0.001").unwrap();
        assert_eq!(s.t_at(0), 0.1);
        assert_eq!(s.t_at(4999), 0.1);
        assert_eq!(s.t_at(5000), 0.01);
        assert_eq!(s.t_at(100000), 0.001);
        assert!(s.is_switch(5000) && !s.is_switch(5001));
        assert_eq!(HeatSchedule::parse(&s.to_string()).unwrap(), s);
        for bad in [
            "",
            "5:0.1",
            "0:0.1,0:0.2",
            "0:0.1,10:0.2,5:0.3",
            "0:-1",
            "0:0",
            "0:nan",
            "0:0.1,x:1",
            "0.1",
        ] {
            assert!(HeatSchedule::parse(bad).is_err(), "{bad} accepted");
        }
    }

    #[test]
    fn k_eff_counts_modes_below_one_over_t() {
        // Unit sphere spectrum l(l+1) with multiplicity 2l+1: 0, 2 x3, 6 x5, 12 x7.
        let mut ev = vec![0.0];
        for l in 1..4usize {
            ev.extend(std::iter::repeat_n((l * (l + 1)) as f64, 2 * l + 1));
        }
        assert_eq!(k_eff(&ev, 1.0), 1);
        assert_eq!(k_eff(&ev, 0.4), 4);
        assert_eq!(k_eff(&ev, 0.1), 9);
        assert_eq!(k_eff(&ev, 0.01), 16);
    }
}
