//! The engine's one runtime dispatch, and the only `unsafe` in the engine besides the documented
//! faer view in `ops/conv.rs`.
//!
//! A hot loop is written once, as plain Rust whose loops the compiler can vectorise, in a
//! [`simd_kernel!`](crate::simd_kernel!): it runs compiled for AVX2 + FMA when the CPU has both
//! (8 f32 lanes), else as the baseline x86-64 build compiles it (SSE2, 4 lanes). Both builds run
//! the same IEEE operations in the same order: the compiler vectorises only across independent
//! lanes, never reassociates a float sum (the lane-order sums of `ops/reduce.rs` fix their order
//! in the code) and never fuses a multiply and an add (Rust does not contract `a * b + c`), so
//! the two give the same bits. The tests compare each kernel with its baseline build.
//!
//! `MATR_SIMD=off` forces the baseline build everywhere (read once per process; `on` or unset:
//! by the CPU). `.ci/run` runs the engine's tests once more with it, so the baseline paths are
//! held to the same parity and gradient checks on hosts that have AVX2. faer's own kernels
//! choose their instructions themselves and ignore it.

use crate::Error;
use std::sync::OnceLock;

/// The environment variable that forces the baseline build.
pub const SIMD_VAR: &str = "MATR_SIMD";

/// What `MATR_SIMD` asks for: `Ok(true)` for `on` or unset (use AVX2 + FMA when the CPU has
/// them), `Ok(false)` for `off`; any other value is an error.
pub fn requested() -> Result<bool, Error> {
    match std::env::var(SIMD_VAR) {
        Err(std::env::VarError::NotPresent) => Ok(true),
        Ok(v) if v == "on" => Ok(true),
        Ok(v) if v == "off" => Ok(false),
        Ok(v) => Err(Error::Invalid {
            op: "simd",
            detail: format!("{SIMD_VAR}={v:?}: expected `on` or `off`"),
        }),
        Err(e) => Err(Error::Invalid {
            op: "simd",
            detail: format!("{SIMD_VAR}: {e}"),
        }),
    }
}

/// Whether a [`simd_kernel!`](crate::simd_kernel!) runs its AVX2 + FMA build: the CPU has both and
/// `MATR_SIMD` is not `off`. Decided on first use; an invalid `MATR_SIMD` (which the `matr`
/// commands refuse at start through [`requested`]) falls back to the baseline build.
#[inline]
pub fn wide() -> bool {
    static WIDE: OnceLock<bool> = OnceLock::new();
    *WIDE.get_or_init(|| requested().unwrap_or(false) && cpu_has_avx2_fma())
}

fn cpu_has_avx2_fma() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Defines a kernel once, as `fn name(arg: Type, ...) -> Ret { body }` (plain loops the
/// compiler can vectorise, no generics, each argument a name): `name(...)` runs it compiled for
/// AVX2 + FMA when [`wide`](crate::simd::wide), else as the baseline build compiles it, and
/// `name::baseline(...)` always as the baseline build (the tests hold the two to the same bits).
/// The body is inlined into both builds, so each is vectorised for its own instruction set; the
/// AVX2 build is a named `#[target_feature]` function, not a closure, because the compiler need
/// not inline a closure into it and then compiles it for the baseline (docs/performance.md).
#[macro_export]
macro_rules! simd_kernel {
    (
        $(#[$attr:meta])*
        $vis:vis fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $(-> $ret:ty)? $body:block
    ) => {
        $(#[$attr])*
        $vis fn $name($($arg: $ty),*) $(-> $ret)? {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx2,fma")]
                unsafe fn wide($($arg: $ty),*) $(-> $ret)? {
                    $name::baseline($($arg),*)
                }
                if $crate::simd::wide() {
                    // SAFETY: `wide()` holds only when the CPU has AVX2 and FMA.
                    return unsafe { wide($($arg),*) };
                }
            }
            $name::baseline($($arg),*)
        }

        #[doc(hidden)]
        $vis mod $name {
            #[allow(unused_imports)]
            use super::*;

            #[inline(always)]
            pub(super) fn baseline($($arg: $ty),*) $(-> $ret)? $body
        }
    };
}

/// faer's AVX-512 kernels return with the upper halves of the vector registers dirty, and until
/// a `vzeroupper` every later legacy-SSE instruction on that core (baseline-built engine code,
/// libm's `expf`) pays a state-transition penalty (docs/performance.md, "The network"). Every
/// faer product is followed by this. By the CPU alone: faer ignores `MATR_SIMD`.
#[inline]
pub(crate) fn clear_upper_state() {
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx")]
        unsafe fn zero_upper() {
            std::arch::x86_64::_mm256_zeroupper()
        }
        if std::arch::is_x86_feature_detected!("avx") {
            // SAFETY: the CPU has AVX (checked just above).
            unsafe { zero_upper() }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The switch is read as set: `MATR_SIMD=off` (the second run of `.ci/run`) must give the
    /// baseline build, or that run would test the AVX2 build twice.
    #[test]
    fn switch_is_honoured() {
        match std::env::var(SIMD_VAR).as_deref() {
            Ok("off") => assert!(!wide(), "{SIMD_VAR}=off but the AVX2 build runs"),
            _ => assert_eq!(wide(), cpu_has_avx2_fma()),
        }
        crate::simd_kernel! {
            fn halve(v: &mut [f32]) {
                v.iter_mut().for_each(|x| *x *= 0.5);
            }
        }
        let mut v = [3.0f32; 9];
        halve(&mut v);
        halve::baseline(&mut v);
        assert_eq!(v, [0.75; 9]);
    }
}
