//! Error type of the numeric core. Every fallible entry point returns [`Error`]; the Python
//! bindings map each variant onto a specific exception class of `deepfuse.errors`.

/// What went wrong, with the name of the offending argument.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Error {
    /// Wrong number of elements or dimensions.
    #[error("{arg}: {msg}")]
    Shape { arg: String, msg: String },
    /// A NaN or infinity where a finite number is required.
    #[error("{arg}: holds a non-finite value at flat index {index}")]
    NonFinite { arg: String, index: usize },
    /// A zero, non-finite or non-unit quaternion.
    #[error("{arg}: {msg}")]
    Quaternion { arg: String, msg: String },
    /// An unusable camera.
    #[error("{arg}: {msg}")]
    Camera { arg: String, msg: String },
    /// An invalid voxel grid.
    #[error("{arg}: {msg}")]
    Grid { arg: String, msg: String },
    /// Any other invalid argument value.
    #[error("{arg}: {msg}")]
    Value { arg: String, msg: String },
    /// The worker pool could not be built.
    #[error("thread pool: {0}")]
    Pool(String),
}

pub type Result<T> = std::result::Result<T, Error>;

impl Error {
    pub fn shape(arg: impl Into<String>, msg: impl Into<String>) -> Self {
        Error::Shape {
            arg: arg.into(),
            msg: msg.into(),
        }
    }
    pub fn value(arg: impl Into<String>, msg: impl Into<String>) -> Self {
        Error::Value {
            arg: arg.into(),
            msg: msg.into(),
        }
    }
    pub fn quaternion(arg: impl Into<String>, msg: impl Into<String>) -> Self {
        Error::Quaternion {
            arg: arg.into(),
            msg: msg.into(),
        }
    }
    pub fn camera(arg: impl Into<String>, msg: impl Into<String>) -> Self {
        Error::Camera {
            arg: arg.into(),
            msg: msg.into(),
        }
    }
    pub fn grid(arg: impl Into<String>, msg: impl Into<String>) -> Self {
        Error::Grid {
            arg: arg.into(),
            msg: msg.into(),
        }
    }
}

/// Fail with [`Error::NonFinite`] on the first non-finite element of `data`.
pub fn check_finite(arg: &str, data: &[f64]) -> Result<()> {
    match data.iter().position(|v| !v.is_finite()) {
        Some(index) => Err(Error::NonFinite {
            arg: arg.to_string(),
            index,
        }),
        None => Ok(()),
    }
}

/// Fail unless `data.len()` is a multiple of `width`; returns the number of rows.
pub fn rows_of(arg: &str, data: &[f64], width: usize) -> Result<usize> {
    if data.len() % width != 0 {
        return Err(Error::shape(
            arg,
            format!("expected rows of {width} values, got {} values", data.len()),
        ));
    }
    Ok(data.len() / width)
}
