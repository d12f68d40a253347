//! How one kernel call executes: which instruction set its inner loops were compiled for, and a
//! flag that stops it early.
//!
//! The kernels with SIMD variants (multi-channel volumes, the probabilistic visual hull, bone
//! cylinders) are compiled several times, once per [`Isa`], and the variant runs that [`Exec`]
//! names. By default ([`Isa::from_env`]) that is the widest set the CPU offers; the
//! `DEEPFUSE_KERNEL` environment variable (`auto`, `avx512`, `avx2` or `baseline`) forces one, for
//! example to compare the paths or to rule one out while debugging. Every variant computes the
//! same float64 expressions in the same order (Rust never contracts `a * b + c` into a fused
//! multiply-add on its own), so all of them give identical volumes, bit for bit.

use std::sync::atomic::{AtomicBool, Ordering};

use crate::error::{Error, Result};

/// Environment variable that forces one kernel variant.
pub const KERNEL_ENV: &str = "DEEPFUSE_KERNEL";

/// An instruction set a kernel variant is compiled for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Isa {
    /// The portable build (SSE2 on x86-64): runs on every CPU.
    Baseline,
    /// AVX2 and FMA (x86-64).
    Avx2,
    /// AVX-512 F/VL/DQ/BW plus AVX2 and FMA (x86-64).
    Avx512,
}

impl Isa {
    /// Every variant, narrowest first.
    pub const ALL: [Isa; 3] = [Isa::Baseline, Isa::Avx2, Isa::Avx512];

    /// The name `DEEPFUSE_KERNEL` uses for this variant.
    pub fn name(self) -> &'static str {
        match self {
            Isa::Baseline => "baseline",
            Isa::Avx2 => "avx2",
            Isa::Avx512 => "avx512",
        }
    }

    /// Whether this CPU can run the variant.
    pub fn is_supported(self) -> bool {
        match self {
            Isa::Baseline => true,
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => {
                use std::arch::is_x86_feature_detected as has;
                has!("avx2") && has!("fma")
            }
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => {
                use std::arch::is_x86_feature_detected as has;
                Isa::Avx2.is_supported() && has!("avx512f") && has!("avx512vl") && has!("avx512dq") && has!("avx512bw")
            }
            #[cfg(not(target_arch = "x86_64"))]
            _ => false,
        }
    }

    /// The variants this CPU can run, narrowest first.
    pub fn supported() -> Vec<Isa> {
        Isa::ALL.into_iter().filter(|i| i.is_supported()).collect()
    }

    /// The widest variant this CPU can run (detected once).
    pub fn best() -> Isa {
        static BEST: std::sync::OnceLock<Isa> = std::sync::OnceLock::new();
        *BEST.get_or_init(|| *Isa::supported().last().unwrap_or(&Isa::Baseline))
    }

    /// The variant named by `value` (a `DEEPFUSE_KERNEL` value; `auto` or empty = [`Isa::best`]).
    /// Fails with an error naming `DEEPFUSE_KERNEL` on an unknown name or a variant this CPU
    /// cannot run.
    pub fn parse(value: &str) -> Result<Isa> {
        let v = value.trim().to_ascii_lowercase();
        if v.is_empty() || v == "auto" {
            return Ok(Isa::best());
        }
        let Some(isa) = Isa::ALL.into_iter().find(|i| i.name() == v) else {
            return Err(Error::value(
                KERNEL_ENV,
                format!("expected one of auto, baseline, avx2, avx512, got {value:?}"),
            ));
        };
        if !isa.is_supported() {
            let names: Vec<_> = Isa::supported().iter().map(|i| i.name()).collect();
            return Err(Error::value(
                KERNEL_ENV,
                format!(
                    "{value:?}: this CPU cannot run that kernel (it supports {})",
                    names.join(", ")
                ),
            ));
        }
        Ok(isa)
    }

    /// The variant `DEEPFUSE_KERNEL` asks for, read at every call so a test can switch it;
    /// [`Isa::best`] when the variable is unset.
    pub fn from_env() -> Result<Isa> {
        match std::env::var(KERNEL_ENV) {
            Ok(v) => Isa::parse(&v),
            Err(std::env::VarError::NotPresent) => Ok(Isa::best()),
            Err(std::env::VarError::NotUnicode(v)) => Err(Error::value(
                KERNEL_ENV,
                format!("expected one of auto, baseline, avx2, avx512, got {v:?}"),
            )),
        }
    }
}

/// A flag that asks a running kernel to stop. Kernels poll it between slices of work (a few
/// microseconds apart) and then return [`Error::Interrupted`].
#[derive(Debug, Default)]
pub struct Cancel(AtomicBool);

impl Cancel {
    /// A flag not yet set.
    pub const fn new() -> Self {
        Cancel(AtomicBool::new(false))
    }

    /// Ask the kernel to stop.
    pub fn cancel(&self) {
        self.0.store(true, Ordering::Relaxed);
    }

    /// Whether [`Cancel::cancel`] has been called.
    pub fn is_cancelled(&self) -> bool {
        self.0.load(Ordering::Relaxed)
    }

    /// `Err(Error::Interrupted)` once cancelled.
    pub fn check(&self) -> Result<()> {
        if self.is_cancelled() {
            Err(Error::Interrupted)
        } else {
            Ok(())
        }
    }
}

/// A flag nobody ever sets, for calls that cannot be cancelled.
static NEVER: Cancel = Cancel::new();

/// How one kernel call executes.
#[derive(Debug, Clone, Copy)]
pub struct Exec<'a> {
    /// The variant of the inner loops. Must be supported by this CPU ([`Exec::new`] checks).
    isa: Isa,
    /// The flag that stops the call: kernels poll it and return [`Error::Interrupted`] once set.
    pub cancel: &'a Cancel,
}

impl<'a> Exec<'a> {
    /// Run with `isa`, stopping early once `cancel` is set. Fails if this CPU cannot run `isa`.
    pub fn new(isa: Isa, cancel: &'a Cancel) -> Result<Self> {
        if !isa.is_supported() {
            return Err(Error::value(
                "isa",
                format!("this CPU cannot run the {} kernel", isa.name()),
            ));
        }
        Ok(Exec { isa, cancel })
    }

    /// The variant this call runs; always one the CPU supports.
    pub fn isa(&self) -> Isa {
        self.isa
    }
}

impl Exec<'static> {
    /// The variant `DEEPFUSE_KERNEL` asks for, never cancelled.
    pub fn from_env() -> Result<Self> {
        Exec::new(Isa::from_env()?, &NEVER)
    }
}

/// Define `$name(isa, args) -> R`, which runs the `#[inline(always)]` function `$body` compiled
/// for the given [`Isa`]: one copy per instruction set, so the loops inside are vectorised for it.
macro_rules! isa_variants {
    ($(#[$doc:meta])* $vis:vis fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $(-> $ret:ty)? => $body:path) => {
        $(#[$doc])*
        $vis fn $name(isa: $crate::exec::Isa, $($arg: $ty),*) $(-> $ret)? {
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx512f,avx512vl,avx512dq,avx512bw,avx2,fma")]
            fn avx512($($arg: $ty),*) $(-> $ret)? {
                $body($($arg),*)
            }
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx2,fma")]
            fn avx2($($arg: $ty),*) $(-> $ret)? {
                $body($($arg),*)
            }
            match isa {
                // SAFETY: an `Isa` reaches a kernel only through `Exec`, whose constructor
                // checked that this CPU has the features the variant was compiled for.
                #[cfg(target_arch = "x86_64")]
                $crate::exec::Isa::Avx512 => unsafe { avx512($($arg),*) },
                // SAFETY: as above, the CPU was checked to support AVX2 and FMA.
                #[cfg(target_arch = "x86_64")]
                $crate::exec::Isa::Avx2 => unsafe { avx2($($arg),*) },
                _ => $body($($arg),*),
            }
        }
    };
}
pub(crate) use isa_variants;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_bad_names_name_the_variable() {
        for isa in Isa::supported() {
            assert_eq!(Isa::parse(isa.name()).unwrap(), isa);
            assert_eq!(Isa::parse(&isa.name().to_uppercase()).unwrap(), isa);
        }
        assert_eq!(Isa::parse("auto").unwrap(), Isa::best());
        assert_eq!(Isa::parse("").unwrap(), Isa::best());
        let e = Isa::parse("sse9").unwrap_err().to_string();
        assert!(e.contains(KERNEL_ENV) && e.contains("sse9"), "{e}");
    }

    #[test]
    fn unsupported_variants_are_refused() {
        for isa in Isa::ALL {
            assert_eq!(Exec::new(isa, &NEVER).is_ok(), isa.is_supported());
            if !isa.is_supported() {
                assert!(Isa::parse(isa.name()).is_err());
            }
        }
        assert!(Isa::Baseline.is_supported());
    }

    #[test]
    fn cancel_flag() {
        let c = Cancel::new();
        assert!(c.check().is_ok());
        c.cancel();
        assert_eq!(c.check(), Err(Error::Interrupted));
    }
}
