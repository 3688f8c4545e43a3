//! Live workers (`RunSpec.live`): how fast a live worker streams, what a late action and a
//! lost control stream do, and when a worker asks a person for help. HG-DAgger with a person
//! for its gate: the learner drives, a person takes over when it errs, and the steps the
//! person drove are the iteration's labels.

use serde::{Deserialize, Serialize};

use super::error::FieldError;

/// What a late person action does: none arrived for longer than `late_after_ms`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum LateAction {
    /// Execute the person's last action again (the learner's proposal before the first).
    #[default]
    Hold,
    /// Take no step until the person's next action arrives.
    Pause,
}

/// What a worker does while its control stream is down.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum ControlLost {
    /// The learner drives again at once; a takeover under way ends.
    #[default]
    Learner,
    /// Take no step until the stream is back.
    Pause,
}

pub const DEFAULT_LIVE_FPS: u32 = 15;
pub const MAX_LIVE_FPS: u32 = 60;
pub const DEFAULT_LATE_AFTER_MS: u32 = 250;
pub const DEFAULT_HELP_TIMEOUT_SECONDS: u32 = 10;

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct LiveSpec {
    /// Steps and frames per second [default: 15; 1 to 60].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub frames_per_second: Option<u32>,
    #[serde(default)]
    pub late_action: LateAction,
    /// How old the newest action may be before it is late [default: 250 ms; 1 to 10000].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub late_after_ms: Option<u32>,
    #[serde(default)]
    pub control_lost: ControlLost,
    /// Ask for help above this uncertainty, in [0, 1] [default: never].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub help_uncertainty: Option<f32>,
    /// How long a worker waits for help [default: 10 s; 1 to 600].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub help_timeout_seconds: Option<u32>,
}

impl LiveSpec {
    pub fn validate(&self) -> Result<(), FieldError> {
        if let Some(fps) = self.frames_per_second {
            if fps == 0 || fps > MAX_LIVE_FPS {
                return Err(FieldError::new(
                    "frames_per_second",
                    format!("{fps} is not in 1..={MAX_LIVE_FPS}"),
                ));
            }
        }
        if let Some(late) = self.late_after_ms {
            if late == 0 || late > 10_000 {
                return Err(FieldError::new(
                    "late_after_ms",
                    format!("{late} is not in 1..=10000"),
                ));
            }
        }
        if let Some(u) = self.help_uncertainty {
            if !(u.is_finite() && (0.0..=1.0).contains(&u)) {
                return Err(FieldError::new(
                    "help_uncertainty",
                    format!("{u} is not in [0, 1]"),
                ));
            }
        }
        if let Some(timeout) = self.help_timeout_seconds {
            if timeout == 0 || timeout > 600 {
                return Err(FieldError::new(
                    "help_timeout_seconds",
                    format!("{timeout} is not in 1..=600"),
                ));
            }
        }
        Ok(())
    }

    pub fn fps(&self) -> u32 {
        self.frames_per_second.unwrap_or(DEFAULT_LIVE_FPS)
    }

    pub fn late_after_ms(&self) -> u32 {
        self.late_after_ms.unwrap_or(DEFAULT_LATE_AFTER_MS)
    }

    pub fn help_timeout_seconds(&self) -> u32 {
        self.help_timeout_seconds
            .unwrap_or(DEFAULT_HELP_TIMEOUT_SECONDS)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn out_of_range_settings_are_refused_naming_the_field() {
        let bad = |spec: LiveSpec| spec.validate().expect_err("refused").field;
        let spec = LiveSpec::default();
        assert!(spec.validate().is_ok());
        assert_eq!(spec.fps(), 15);
        let fps = LiveSpec {
            frames_per_second: Some(61),
            ..spec
        };
        assert_eq!(bad(fps), "frames_per_second");
        let help = LiveSpec {
            help_uncertainty: Some(1.5),
            ..spec
        };
        assert_eq!(bad(help), "help_uncertainty");
        let timeout = LiveSpec {
            help_timeout_seconds: Some(0),
            ..spec
        };
        assert_eq!(bad(timeout), "help_timeout_seconds");
    }
}
