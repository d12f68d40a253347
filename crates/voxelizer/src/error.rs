//! Error type of the numeric core. Every fallible entry point returns [`Error`]; the Python
//! bindings map each variant onto a specific exception class of `deepfuse.errors` and copy the
//! structured parts ([`Error::argument`], [`Error::row`], [`Error::flat_index`],
//! [`Error::detail`]) onto the exception as attributes, so callers never parse the message.

/// What went wrong, with the name of the offending argument and, where one element of it is at
/// fault, that element's position as data (never baked into the name).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Error {
    /// Wrong number of elements or dimensions: a flat array whose length is not a multiple of
    /// its row width, a packed camera or grid of the wrong length, two arrays (or a batch's
    /// mattes and its frames x cameras) that do not match in count, a matte whose size is not
    /// its camera's image size or that has 2^31 pixels or more, a crop outside its image; in the bindings, a wrong shape or an
    /// array that is not C-contiguous.
    #[error("{arg}: {msg}")]
    Shape {
        /// Name of the offending argument as the core calls it (`"points"`, `"mattes[0][2]"`).
        arg: String,
        /// What is wrong with it ([`Error::detail`]).
        msg: String,
    },
    /// A NaN or infinity where a finite number is required (packed cameras and grids, the
    /// fields of a [`crate::camera::Camera`] written by hand (see
    /// [`crate::camera::Camera::check`]), quaternions, vectors, matrices, bone starts and
    /// directions; see [`check_finite`]).
    #[error("{arg}: holds a non-finite value at flat index {index}")]
    NonFinite {
        /// Name of the argument (`"q"`, `"cameras[2]"`, `"grids[0]"`; a camera's field,
        /// `"cameras[2].fx"`, for a camera written by hand).
        arg: String,
        /// Row-major flat index of the first non-finite element in `arg`'s data (for a packed
        /// camera or grid, the position in its record).
        index: usize,
    },
    /// A zero or non-unit quaternion: row `row` of the `(n, 4)` array `arg` (`None`: the
    /// argument as a whole). Displays as `q[7]: is a zero quaternion`.
    #[error("{arg}{}: {msg}", describe_row(*.row))]
    Quaternion {
        /// Name of the quaternion array (`"q"`, `"a"`, `"b"`).
        arg: String,
        /// Row of the `(n, 4)` array at fault; `None` for the argument as a whole.
        row: Option<usize>,
        /// What is wrong (`"is a zero quaternion"`, the norm found).
        msg: String,
    },
    /// An unusable camera (raised by [`crate::camera::Camera::from_packed`], and by
    /// [`crate::camera::Camera::check`], which every kernel runs on each of its cameras): zero
    /// `fx` or `fy`, an `R` that is not a proper rotation, an unknown distortion model code
    /// (packed records), an image size that is not an integer in
    /// `1..=`[`crate::camera::MAX_IMAGE_SIDE`].
    #[error("{arg}: {msg}")]
    Camera {
        /// Name of the camera (`"cameras[2]"`).
        arg: String,
        /// What is wrong with it.
        msg: String,
    },
    /// An invalid voxel grid (raised by [`crate::grid::Grid::from_packed`] and
    /// [`crate::grid::Grid::check`]): a voxel size that is not positive, a resolution outside
    /// `1..=`[`crate::grid::MAX_RESOLUTION`]; or a batch whose grids differ in resolution.
    #[error("{arg}: {msg}")]
    Grid {
        /// Name of the grid (`"grid"`, `"grids[3]"`).
        arg: String,
        /// What is wrong with it.
        msg: String,
    },
    /// Any other invalid argument value; `row` is the row of a flat `(n, k)` array at fault
    /// (for example the matrix `m[3]` that is not a rotation), `None` for the argument as a whole.
    #[error("{arg}{}: {msg}", describe_row(*.row))]
    Value {
        /// Name of the argument, or of the environment variable (`"radius"`, `"m"`,
        /// `"DEEPFUSE_NUM_THREADS"`, `"DEEPFUSE_KERNEL"`).
        arg: String,
        /// Row of the flat `(n, k)` array at fault; `None` for the argument as a whole.
        row: Option<usize>,
        /// What is wrong with it.
        msg: String,
    },
    /// The worker pool could not be built; holds rayon's message.
    #[error("thread pool: {0}")]
    Pool(String),
    /// An output buffer could not be allocated: `bytes` is the request (`None` if it does not
    /// even fit in an address), `available` what the system reported as free, where known.
    #[error("{what}: cannot allocate {}{}", describe_bytes(*.bytes), describe_available(*.available))]
    Alloc {
        /// What the buffer was for (`"multi-channel volumes (8 frames x 4 cameras x 64^3
        /// voxels)"`).
        what: String,
        /// Size of the request in bytes; `None` where it overflows `usize`.
        bytes: Option<usize>,
        /// Bytes the system reported as available (see [`crate::alloc::available_bytes`]);
        /// `None` where unknown or not consulted.
        available: Option<u64>,
    },
    /// The call was cancelled (Ctrl-C in Python) before it finished.
    #[error("interrupted")]
    Interrupted,
}

/// `"[7]"` for row 7, `""` for none.
fn describe_row(row: Option<usize>) -> String {
    row.map_or_else(String::new, |r| format!("[{r}]"))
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

/// The result of every fallible entry point of the crate.
pub type Result<T> = std::result::Result<T, Error>;

impl Error {
    /// [`Error::Shape`] about argument `arg`.
    pub fn shape(arg: impl Into<String>, msg: impl Into<String>) -> Self {
        Error::Shape {
            arg: arg.into(),
            msg: msg.into(),
        }
    }
    /// [`Error::Value`] about argument `arg` as a whole.
    pub fn value(arg: impl Into<String>, msg: impl Into<String>) -> Self {
        Error::Value {
            arg: arg.into(),
            row: None,
            msg: msg.into(),
        }
    }
    /// [`Error::Value`] for row `row` of the flat array `arg`.
    pub fn value_at(arg: impl Into<String>, row: usize, msg: impl Into<String>) -> Self {
        Error::Value {
            arg: arg.into(),
            row: Some(row),
            msg: msg.into(),
        }
    }
    /// [`Error::Quaternion`] about the quaternion argument `arg` as a whole.
    pub fn quaternion(arg: impl Into<String>, msg: impl Into<String>) -> Self {
        Error::Quaternion {
            arg: arg.into(),
            row: None,
            msg: msg.into(),
        }
    }
    /// [`Error::Quaternion`] for row `row` of the flat `(n, 4)` array `arg`.
    pub fn quaternion_at(arg: impl Into<String>, row: usize, msg: impl Into<String>) -> Self {
        Error::Quaternion {
            arg: arg.into(),
            row: Some(row),
            msg: msg.into(),
        }
    }
    /// [`Error::Camera`] about camera `arg`.
    pub fn camera(arg: impl Into<String>, msg: impl Into<String>) -> Self {
        Error::Camera {
            arg: arg.into(),
            msg: msg.into(),
        }
    }
    /// [`Error::Grid`] about grid `arg`.
    pub fn grid(arg: impl Into<String>, msg: impl Into<String>) -> Self {
        Error::Grid {
            arg: arg.into(),
            msg: msg.into(),
        }
    }
}

impl Error {
    /// The name of the offending argument (`"q"`, `"cameras[2]"`, `"DEEPFUSE_NUM_THREADS"`);
    /// `None` for errors about no argument (allocation, thread pool, interruption).
    pub fn argument(&self) -> Option<&str> {
        match self {
            Error::Shape { arg, .. }
            | Error::NonFinite { arg, .. }
            | Error::Quaternion { arg, .. }
            | Error::Camera { arg, .. }
            | Error::Grid { arg, .. }
            | Error::Value { arg, .. } => Some(arg),
            Error::Pool(_) | Error::Alloc { .. } | Error::Interrupted => None,
        }
    }

    /// The row of the flat `(n, k)` array [`Error::argument`] at fault, where one row is.
    pub fn row(&self) -> Option<usize> {
        match self {
            Error::Quaternion { row, .. } | Error::Value { row, .. } => *row,
            _ => None,
        }
    }

    /// The flat index (into the argument's data, row-major) of a non-finite value.
    pub fn flat_index(&self) -> Option<usize> {
        match self {
            Error::NonFinite { index, .. } => Some(*index),
            _ => None,
        }
    }

    /// What is wrong, without the argument and row that the full message starts with
    /// (`"is a zero quaternion"` of `"q[7]: is a zero quaternion"`); the whole message for
    /// errors about no argument.
    pub fn detail(&self) -> String {
        match self {
            Error::Shape { msg, .. }
            | Error::Quaternion { msg, .. }
            | Error::Camera { msg, .. }
            | Error::Grid { msg, .. }
            | Error::Value { msg, .. } => msg.clone(),
            Error::NonFinite { index, .. } => format!("holds a non-finite value at flat index {index}"),
            Error::Pool(_) | Error::Alloc { .. } | Error::Interrupted => self.to_string(),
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

#[cfg(test)]
mod tests {
    use super::*;

    /// The message is the argument, its row, then the detail: what the bindings' attributes
    /// (`argument`, `row`, `detail`) rebuild it from.
    #[test]
    fn messages_are_argument_row_and_detail() {
        let cases = [
            (
                Error::quaternion_at("q", 7, "is a zero quaternion"),
                "q[7]: is a zero quaternion",
            ),
            (
                Error::quaternion("q", "is a zero quaternion"),
                "q: is a zero quaternion",
            ),
            (Error::value_at("m", 3, "is not a rotation"), "m[3]: is not a rotation"),
            (Error::value("radius", "must be >= 0"), "radius: must be >= 0"),
            (Error::shape("v", "bad"), "v: bad"),
            (Error::camera("cameras[2]", "singular"), "cameras[2]: singular"),
            (Error::grid("grid", "bad"), "grid: bad"),
            (
                Error::NonFinite {
                    arg: "q".into(),
                    index: 28,
                },
                "q: holds a non-finite value at flat index 28",
            ),
        ];
        for (e, text) in cases {
            assert_eq!(e.to_string(), text);
            let row = e.row().map_or_else(String::new, |r| format!("[{r}]"));
            assert_eq!(format!("{}{row}: {}", e.argument().unwrap(), e.detail()), text);
        }
        let q = Error::quaternion_at("q", 7, "x");
        assert_eq!((q.argument(), q.row(), q.flat_index()), (Some("q"), Some(7), None));
        let nf = check_finite("v", &[1.0, 2.0, f64::NAN]).unwrap_err();
        assert_eq!((nf.argument(), nf.row(), nf.flat_index()), (Some("v"), None, Some(2)));
        for e in [Error::Pool("no threads".into()), Error::Interrupted] {
            assert_eq!((e.argument(), e.row(), e.flat_index()), (None, None, None));
            assert_eq!(e.detail(), e.to_string());
        }
        let alloc = Error::Alloc {
            what: "volumes".into(),
            bytes: Some(1 << 30),
            available: None,
        };
        assert_eq!(alloc.argument(), None);
        assert_eq!(alloc.detail(), "volumes: cannot allocate 1.0 GiB (1073741824 bytes)");
    }
}
