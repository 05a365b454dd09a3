//! The error type of furrow's library.

use std::fmt;
use std::path::PathBuf;

/// Everything that can go wrong in furrow, with enough context to act on.
#[derive(Debug)]
pub enum Error {
    /// Operand shapes do not fit the op; the message names the op and the shapes.
    Shape {
        /// The op that rejected its operands.
        op: &'static str,
        /// What was wrong, naming the shapes.
        msg: String,
    },
    /// A misuse of autodiff (an input that does not require gradients, an unused input, ...).
    Autograd(String),
    /// A bad argument value (not a shape problem): a negative size, an unknown option.
    Invalid(String),
    /// A numerical problem such as a NaN loss.
    Numeric(String),
    /// Reading or writing a file failed.
    Io {
        /// The file.
        path: PathBuf,
        /// The operating-system error.
        source: std::io::Error,
    },
    /// A file was read but its contents are wrong (a weights file with a missing tensor, ...).
    Format {
        /// The file.
        path: PathBuf,
        /// What is wrong with it.
        msg: String,
    },
}

/// Result with furrow's [`Error`].
pub type Result<T> = std::result::Result<T, Error>;

impl Error {
    /// A shape error for `op`.
    pub fn shape(op: &'static str, msg: impl Into<String>) -> Self {
        Error::Shape {
            op,
            msg: msg.into(),
        }
    }
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Error::Shape { op, msg } => write!(f, "shape error in {op}: {msg}"),
            Error::Autograd(m) => write!(f, "autograd error: {m}"),
            Error::Invalid(m) => write!(f, "invalid argument: {m}"),
            Error::Numeric(m) => write!(f, "numerical error: {m}"),
            Error::Io { path, source } => write!(f, "{}: {source}", path.display()),
            Error::Format { path, msg } => write!(f, "{}: {msg}", path.display()),
        }
    }
}

impl std::error::Error for Error {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            Error::Io { source, .. } => Some(source),
            _ => None,
        }
    }
}
