//! The engine's error type: every failure names the op and what was wrong with its operands.

use std::fmt;

/// Everything an op, the tape or the optimiser can reject.
#[derive(Clone, Debug, PartialEq)]
pub enum Error {
    /// Operand shapes do not fit the op; `detail` names every shape involved.
    Shape { op: &'static str, detail: String },
    /// An index (row index, neighbour-table entry, slice bound) is out of range.
    Index { op: &'static str, detail: String },
    /// An axis argument does not exist for the operand's rank, or is repeated.
    Axis {
        op: &'static str,
        axis: usize,
        ndim: usize,
    },
    /// `backward` needs a loss with exactly one element.
    NotScalar { op: &'static str, shape: Vec<usize> },
    /// A configuration value is invalid (zero stride, groups not dividing channels, ...).
    Invalid { op: &'static str, detail: String },
    /// A value was released (inference mode) or freed by `backward` and then used again.
    Released { op: &'static str, var: u32 },
    /// A variable used on a tape that did not make it, or on its tape after the backward pass
    /// that consumed it (tape ids are never reused).
    ForeignVar {
        op: &'static str,
        var: u32,
        var_tape: u32,
        tape: u32,
    },
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Error::Shape { op, detail } => write!(f, "{op}: shape mismatch: {detail}"),
            Error::Index { op, detail } => write!(f, "{op}: index out of range: {detail}"),
            Error::Axis { op, axis, ndim } => {
                write!(
                    f,
                    "{op}: axis {axis} is invalid for a tensor of rank {ndim}"
                )
            }
            Error::NotScalar { op, shape } => {
                write!(
                    f,
                    "{op}: expected a tensor with one element, got shape {shape:?}"
                )
            }
            Error::Invalid { op, detail } => write!(f, "{op}: {detail}"),
            Error::Released { op, var } => write!(
                f,
                "{op}: the value of variable {var} was released or consumed by backward"
            ),
            Error::ForeignVar {
                op,
                var,
                var_tape,
                tape,
            } => write!(
                f,
                "{op}: variable {var} belongs to tape {var_tape}, not to this tape ({tape}; \
                 a tape gets a new id at every backward)"
            ),
        }
    }
}

impl std::error::Error for Error {}
