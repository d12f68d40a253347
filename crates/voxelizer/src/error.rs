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
    /// An output buffer could not be allocated: `bytes` is the request (`None` if it does not
    /// even fit in an address), `available` what the system reported as free, where known.
    #[error("{what}: cannot allocate {}{}", describe_bytes(*.bytes), describe_available(*.available))]
    Alloc {
        what: String,
        bytes: Option<usize>,
        available: Option<u64>,
    },
    /// The call was cancelled (Ctrl-C in Python) before it finished.
    #[error("interrupted")]
    Interrupted,
}

fn gib(bytes: f64) -> String {
    format!("{:.1} GiB", bytes / (1u64 << 30) as f64)
}

fn describe_bytes(bytes: Option<usize>) -> String {
    match bytes {
        Some(b) => format!("{} ({b} bytes)", gib(b as f64)),
        None => "more bytes than the address space holds".to_string(),
    }
}

fn describe_available(available: Option<u64>) -> String {
    match available {
        Some(a) => format!("; about {} of memory is available", gib(a as f64)),
        None => String::new(),
    }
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
    if !data.len().is_multiple_of(width) {
        return Err(Error::shape(
            arg,
            format!("expected rows of {width} values, got {} values", data.len()),
        ));
    }
    Ok(data.len() / width)
}
