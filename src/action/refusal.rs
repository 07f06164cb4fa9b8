//! Why model output was not turned into motion: what the contract's limits and every codec's
//! parse refuse with.

/// Why model output was not turned into motion.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Refusal {
    #[error("token {id} at position {position} is not allowed there")]
    WrongToken { position: usize, id: u32 },
    #[error("expected {expected} action tokens (plus the end token), got {got}")]
    WrongCount { expected: usize, got: usize },
    #[error("{dim} = {value} is outside the accepted range [{min}, {max}]")]
    OutOfRange {
        dim: &'static str,
        value: f32,
        min: f32,
        max: f32,
    },
    #[error("{dim}: {text:?} is not a number in the codec's format")]
    NotANumber { dim: &'static str, text: String },
}

impl Refusal {
    /// A stable short name, for counters and reports.
    pub fn kind(&self) -> &'static str {
        match self {
            Refusal::WrongToken { .. } => "wrong_token",
            Refusal::WrongCount { .. } => "wrong_count",
            Refusal::OutOfRange { .. } => "out_of_range",
            Refusal::NotANumber { .. } => "not_a_number",
        }
    }
}
