//! MinkUNeXt architecture configurations: the published `paper` widths and the width-scaled `small` (×0.5) and
//! `tiny` (×0.25) variants. Every config has the same 171 state_dict keys; only the widths differ.
//!
//! Pure data; no tensors here.

use super::NetError;
use std::fmt;
use std::str::FromStr;

/// One MinkUNeXt width configuration.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum MinkConfig {
    /// INIT_DIM 32, PLANES (32,64,128,256,192,192,128,128), 512-d output (the official checkpoints).
    Paper,
    /// INIT_DIM 16, PLANES (16,32,64,128,96,96,64,64), 256-d output.
    Small,
    /// INIT_DIM 8, PLANES (8,16,32,64,48,48,32,32), 128-d output.
    Tiny,
}

impl MinkConfig {
    /// All configurations.
    pub const ALL: [MinkConfig; 3] = [MinkConfig::Paper, MinkConfig::Small, MinkConfig::Tiny];

    /// The name stored in weights metadata (`paper`, `small`, `tiny`).
    pub fn name(self) -> &'static str {
        match self {
            MinkConfig::Paper => "paper",
            MinkConfig::Small => "small",
            MinkConfig::Tiny => "tiny",
        }
    }

    /// Width of the stem (INIT_DIM).
    pub fn init_dim(self) -> usize {
        match self {
            MinkConfig::Paper => 32,
            MinkConfig::Small => 16,
            MinkConfig::Tiny => 8,
        }
    }

    /// The eight block widths (PLANES).
    pub fn planes(self) -> [usize; 8] {
        let s = match self {
            MinkConfig::Paper => 4,
            MinkConfig::Small => 2,
            MinkConfig::Tiny => 1,
        };
        [8, 16, 32, 64, 48, 48, 32, 32].map(|p| p * s)
    }

    /// Descriptor length (output channels of `final`).
    pub fn out_dim(self) -> usize {
        match self {
            MinkConfig::Paper => 512,
            MinkConfig::Small => 256,
            MinkConfig::Tiny => 128,
        }
    }
}

impl fmt::Display for MinkConfig {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for MinkConfig {
    type Err = NetError;
    fn from_str(s: &str) -> Result<Self, NetError> {
        MinkConfig::ALL
            .into_iter()
            .find(|c| c.name() == s)
            .ok_or_else(|| NetError::UnknownConfig(s.to_string()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn widths_match_the_fixed_configs() {
        assert_eq!(
            MinkConfig::Paper.planes(),
            [32, 64, 128, 256, 192, 192, 128, 128]
        );
        assert_eq!(
            MinkConfig::Small.planes(),
            [16, 32, 64, 128, 96, 96, 64, 64]
        );
        assert_eq!(MinkConfig::Tiny.planes(), [8, 16, 32, 64, 48, 48, 32, 32]);
        assert_eq!("tiny".parse::<MinkConfig>().unwrap(), MinkConfig::Tiny);
        assert!(matches!(
            "huge".parse::<MinkConfig>(),
            Err(NetError::UnknownConfig(_))
        ));
    }
}
