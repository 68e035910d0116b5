//! The paper's two training phases, and which of them a run does.

/// One training phase. Stored histories and logs use the paper's numbers (1, 2).
#[derive(
    Debug, Clone, Copy, Default, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize,
)]
#[serde(into = "u8", try_from = "u8")]
pub enum Phase {
    /// Phase 1: camera, depth and point losses with their confidence terms, query frame 0; the
    /// intrinsic embedding learns at the fast rate, the motion head and the query embedding are
    /// frozen.
    #[default]
    Reconstruction,
    /// Phase 2: the motion loss on motion targets towards a random query frame, no confidence
    /// terms; the motion head and the query embedding learn at the fast rate.
    Motion,
}

impl Phase {
    /// The paper's number of the phase.
    pub fn number(self) -> u8 {
        match self {
            Phase::Reconstruction => 1,
            Phase::Motion => 2,
        }
    }
}

impl From<Phase> for u8 {
    fn from(p: Phase) -> u8 {
        p.number()
    }
}

impl TryFrom<u8> for Phase {
    type Error = String;
    fn try_from(n: u8) -> Result<Self, String> {
        match n {
            1 => Ok(Phase::Reconstruction),
            2 => Ok(Phase::Motion),
            o => Err(format!("training phase must be 1 or 2, got {o}")),
        }
    }
}

impl std::fmt::Display for Phase {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}", self.number())
    }
}

/// Which phases a run does (`--phase 1|2|both`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum Phases {
    One,
    Two,
    Both,
}

impl std::str::FromStr for Phases {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "1" => Ok(Phases::One),
            "2" => Ok(Phases::Two),
            "both" => Ok(Phases::Both),
            o => Err(format!("--phase must be 1, 2 or both, got {o:?}")),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn phases_keep_their_numbers_in_json() {
        assert_eq!(serde_json::to_string(&Phase::Motion).unwrap(), "2");
        let p: Phase = serde_json::from_str("1").unwrap();
        assert_eq!(p, Phase::Reconstruction);
        let e = serde_json::from_str::<Phase>("3").unwrap_err().to_string();
        assert!(e.contains("1 or 2, got 3"), "{e}");
        assert_eq!(Phase::Motion.to_string(), "2");
    }

    #[test]
    fn cli_phase_names_parse() {
        assert_eq!("1".parse::<Phases>(), Ok(Phases::One));
        assert_eq!("2".parse::<Phases>(), Ok(Phases::Two));
        assert_eq!("both".parse::<Phases>(), Ok(Phases::Both));
        assert!("3".parse::<Phases>().unwrap_err().contains("\"3\""));
    }
}
