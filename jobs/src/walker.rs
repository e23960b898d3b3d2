//! What walks an episode towards a goal image: one trait behind the explorer, the held-out
//! evaluation and the robot bridge, so that the paper's VLA policy and the feature policy
//! (`data_samples/models/nav-policy`) are two implementations of one thing.
//!
//! A [`GoalPolicy`] begins a [`GoalSession`] per episode from the goal image; the session is
//! asked for an action on each frame and told what was executed (the bump reflex may have
//! replaced the proposal) and whether it collided.

use alldaynav_models::nav::policy::{NavPolicy, NavPolicySession};
use alldaynav_models::policy::{PolicySession, VlaPolicy, image_tensor};
use alldaynav_sim::env::Action;
use image::RgbImage;

use crate::JobError;
use crate::sim_episodes::{BumpRecovery, decision_action};

/// A policy that walks towards a goal image.
pub trait GoalPolicy {
    /// What it is, for logs (`vla:<folder>` or `nav:<folder>`).
    fn describe(&self) -> String;
    /// An episode towards `goal`.
    fn begin<'a>(&'a self, goal: &RgbImage) -> Result<Box<dyn GoalSession + 'a>, JobError>;
}

/// One episode of a [`GoalPolicy`].
pub trait GoalSession {
    /// The action to take on `frame`.
    fn act(&mut self, frame: &RgbImage) -> Result<Action, JobError>;
    /// After the environment's step: the action executed and whether it collided.
    fn executed(&mut self, action: &Action, collided: bool);
}

impl GoalPolicy for VlaPolicy {
    fn describe(&self) -> String {
        "vla".into()
    }

    fn begin<'a>(&'a self, goal: &RgbImage) -> Result<Box<dyn GoalSession + 'a>, JobError> {
        let goal = image_tensor(goal, self.config(), self.device())?;
        Ok(Box::new(VlaSession { policy: self, session: PolicySession::new(self, &goal)? }))
    }
}

struct VlaSession<'a> {
    policy: &'a VlaPolicy,
    session: PolicySession<'a>,
}

impl GoalSession for VlaSession<'_> {
    fn act(&mut self, frame: &RgbImage) -> Result<Action, JobError> {
        let frame = image_tensor(frame, self.policy.config(), self.policy.device())?;
        Ok(decision_action(&self.session.step(&frame)?))
    }

    // The VLA policy keeps its own history of frames; what was executed is not an input.
    fn executed(&mut self, _action: &Action, _collided: bool) {}
}

impl GoalPolicy for NavPolicy {
    fn describe(&self) -> String {
        format!("nav:{}", self.dir.display())
    }

    fn begin<'a>(&'a self, goal: &RgbImage) -> Result<Box<dyn GoalSession + 'a>, JobError> {
        Ok(Box::new(NavSession(self.session(goal)?)))
    }
}

struct NavSession<'a>(NavPolicySession<'a>);

impl GoalSession for NavSession<'_> {
    fn act(&mut self, frame: &RgbImage) -> Result<Action, JobError> {
        Ok(self.0.decide(frame)?.action)
    }

    fn executed(&mut self, action: &Action, collided: bool) {
        self.0.advance(action, collided);
    }
}

/// A session behind the [`BumpRecovery`] reflex: after a collision the reflex's turns are
/// what is executed (and what the inner session is told was executed).
pub struct WithBumpRecovery<'a> {
    inner: Box<dyn GoalSession + 'a>,
    bump: BumpRecovery,
    collided: bool,
}

impl<'a> WithBumpRecovery<'a> {
    pub fn new(inner: Box<dyn GoalSession + 'a>, seed: u64) -> Self {
        Self { inner, bump: BumpRecovery::new(seed), collided: false }
    }
}

impl GoalSession for WithBumpRecovery<'_> {
    fn act(&mut self, frame: &RgbImage) -> Result<Action, JobError> {
        // The policy sees every frame (its history stays whole), the reflex may override.
        let proposed = self.inner.act(frame)?;
        Ok(self.bump.action(proposed, self.collided))
    }

    fn executed(&mut self, action: &Action, collided: bool) {
        self.inner.executed(action, collided);
        self.collided = collided;
    }
}

/// Which policy a lifelong run, an exploration or a bridge session walks with.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum WalkingPolicy {
    /// The paper's VLA policy (`data_samples/models/policy-tiny`), which the online
    /// optimiser's CQL + BC trains.
    #[default]
    Vla,
    /// The feature policy (`data_samples/models/nav-policy`, issue 43's recipe): SR 0.69 on
    /// the S1-S5 protocol against policy-tiny's 0.09. Its online learner is not built yet, so
    /// a run that walks with it does not learn (`learn: false`).
    Nav,
}

impl WalkingPolicy {
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Vla => "vla",
            Self::Nav => "nav",
        }
    }

    /// Whether the online optimiser trains this policy (publishes its checkpoints): the VLA
    /// policy by CQL + BC, the feature policy by hindsight BC (`alldaynav_nav::online`).
    pub fn trained_online(self) -> bool {
        matches!(self, Self::Vla | Self::Nav)
    }

    pub fn from_name(name: &str) -> Option<Self> {
        match name {
            "vla" => Some(Self::Vla),
            "nav" => Some(Self::Nav),
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A session that always proposes one forward step and records what it was told.
    struct Forward(std::rc::Rc<std::cell::RefCell<Vec<(Action, bool)>>>);

    impl GoalSession for Forward {
        fn act(&mut self, _frame: &RgbImage) -> Result<Action, JobError> {
            let mut w = [[0.0; 3]; alldaynav_sim::env::WAYPOINTS];
            w[0] = [0.25, 0.0, 0.0];
            Ok(Action { waypoints: w, stop: false })
        }
        fn executed(&mut self, action: &Action, collided: bool) {
            self.0.borrow_mut().push((*action, collided));
        }
    }

    #[test]
    fn the_bump_reflex_turns_after_a_collision_and_tells_the_policy() {
        let told = std::rc::Rc::new(std::cell::RefCell::new(Vec::new()));
        let mut s = WithBumpRecovery::new(Box::new(Forward(told.clone())), 3);
        let frame = RgbImage::new(4, 4);
        let a = s.act(&frame).unwrap();
        assert_eq!(a.waypoints[0], [0.25, 0.0, 0.0], "no collision yet: the policy's step");
        s.executed(&a, true);
        let turn = s.act(&frame).unwrap();
        assert_eq!(turn.waypoints[0][0], 0.0, "after a bump the reflex turns in place");
        assert_ne!(turn.waypoints[0][2], 0.0);
        s.executed(&turn, false);
        let told = told.borrow();
        assert_eq!(told.len(), 2);
        assert!(told[0].1, "the collision reached the policy");
        assert_eq!(told[1].0, turn, "the policy is told the reflex's turn was executed");
    }

    #[test]
    fn walking_policy_names_round_trip() {
        for p in [WalkingPolicy::Vla, WalkingPolicy::Nav] {
            assert_eq!(WalkingPolicy::from_name(p.as_str()), Some(p));
        }
        assert_eq!(WalkingPolicy::from_name("tiny"), None);
    }
}
