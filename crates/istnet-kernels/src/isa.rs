//! The one CPU-feature decision: which instruction set the kernels use,
//! made once when a plan is made and kept in each kernel the plan holds.
//!
//! An [`Isa`] exists only for a level this CPU runs ([`Isa::new`] checks
//! the CPU), so a kernel that holds one may call the `unsafe fn`s of its
//! level: that is every target-feature function's safety argument.
//! `ISTNET_ISA` (`avx512vnni`, `avx512`, `avxvnni`, `avx2`, `portable` on
//! x86-64; `dotprod`, `neon` on aarch64) picks a lower level than the
//! CPU's best, so that every path runs, and is tested, on one machine.
//! tract's own kernels follow the CPU whatever the level, or tract's
//! `TRACT_CPU_ISA`, which [`Level::tract_cpu_isa`] spells for the same
//! level: both set, a process runs the whole plan as a CPU of that level
//! would.

use std::fmt;

use anyhow::bail;
use tract_onnx::prelude::TractResult;

/// The variable that overrides the detected level.
pub const ISTNET_ISA: &str = "ISTNET_ISA";

/// An instruction-set level, from the most portable up, per architecture.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Level {
    /// Plain Rust, every CPU (x86-64 without AVX2, or another
    /// architecture).
    Portable,
    /// x86-64 with AVX2 and FMA.
    Avx2,
    /// x86-64 at `Avx2` with AVX-VNNI, the VEX form of `vpdpbusd`, and
    /// no AVX-512 instructions (Intel's Gracemont cores, which have none:
    /// N100 class boards).
    AvxVnni,
    /// x86-64 with AVX-512F as well as AVX2 and FMA.
    Avx512,
    /// x86-64 at `Avx512` with AVX-512 VNNI, BW and VL: the int8 products'
    /// `vpdpbusd` (Intel Ice Lake and later servers, AMD Zen 4 and later).
    Avx512Vnni,
    /// aarch64 without the dot-product instructions (Cortex-A72: a
    /// Raspberry Pi 4).
    Neon,
    /// aarch64 with the dot-product instructions (Cortex-A76 and later).
    Dotprod,
}

impl Level {
    /// Every level, in the order of [`Isa::supported`].
    pub const ALL: [Level; 7] = [
        Level::Portable,
        Level::Avx2,
        Level::AvxVnni,
        Level::Avx512,
        Level::Avx512Vnni,
        Level::Neon,
        Level::Dotprod,
    ];

    /// The name `ISTNET_ISA` takes.
    pub const fn name(self) -> &'static str {
        match self {
            Level::Portable => "portable",
            Level::Avx2 => "avx2",
            Level::AvxVnni => "avxvnni",
            Level::Avx512 => "avx512",
            Level::Avx512Vnni => "avx512vnni",
            Level::Neon => "neon",
            Level::Dotprod => "dotprod",
        }
    }

    pub fn from_name(name: &str) -> Option<Level> {
        Level::ALL.into_iter().find(|l| l.name() == name)
    }

    /// The value of tract's `TRACT_CPU_ISA` that takes from tract's
    /// kernels what a CPU of this level lacks (read once per process, so
    /// set before the first plan is made; empty: nothing to take). For a
    /// level of this architecture: tract refuses another's features.
    pub const fn tract_cpu_isa(self) -> &'static str {
        const ABOVE_AVX2: &str = "-avx512f,-avx512vnni,-avx512fp16,-avxvnni,-amx-int8,-amx-bf16";
        match self {
            #[cfg(target_arch = "x86_64")]
            Level::Portable => {
                "-avx,-avx2,-fma,-f16c,-avx512f,-avx512vnni,-avx512fp16,-avxvnni,-amx-int8,-amx-bf16"
            }
            #[cfg(not(target_arch = "x86_64"))]
            Level::Portable => "",
            Level::Avx2 => ABOVE_AVX2,
            Level::AvxVnni => "-avx512f,-avx512vnni,-avx512fp16,-amx-int8,-amx-bf16",
            Level::Avx512 => "-avx512vnni,-avxvnni,-amx-int8,-amx-bf16",
            Level::Avx512Vnni => "",
            Level::Neon => "-dotprod,-fp16,-sve2,-sme,-sme2",
            Level::Dotprod => "-sve2,-sme,-sme2",
        }
    }

    /// Whether this CPU has the instructions of the level.
    fn runs_here(self) -> bool {
        match self {
            #[cfg(target_arch = "x86_64")]
            Level::Portable => true,
            #[cfg(target_arch = "x86_64")]
            Level::Avx2 => {
                std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
            }
            #[cfg(target_arch = "x86_64")]
            Level::AvxVnni => {
                Level::Avx2.runs_here() && std::arch::is_x86_feature_detected!("avxvnni")
            }
            #[cfg(target_arch = "x86_64")]
            Level::Avx512 => {
                Level::Avx2.runs_here() && std::arch::is_x86_feature_detected!("avx512f")
            }
            #[cfg(target_arch = "x86_64")]
            Level::Avx512Vnni => {
                Level::Avx512.runs_here()
                    && std::arch::is_x86_feature_detected!("avx512vnni")
                    && std::arch::is_x86_feature_detected!("avx512bw")
                    && std::arch::is_x86_feature_detected!("avx512vl")
            }
            #[cfg(target_arch = "aarch64")]
            Level::Neon => true,
            #[cfg(target_arch = "aarch64")]
            Level::Dotprod => std::arch::is_aarch64_feature_detected!("dotprod"),
            #[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
            Level::Portable => true,
            _ => false,
        }
    }
}

/// A level this CPU runs.
#[derive(Clone, Copy, PartialEq, Eq, Hash)]
pub struct Isa(Level);

impl Isa {
    /// `level` where this CPU runs it.
    pub fn new(level: Level) -> Option<Isa> {
        level.runs_here().then_some(Isa(level))
    }

    /// Every level this CPU runs, the most portable first.
    pub fn supported() -> Vec<Isa> {
        Level::ALL.into_iter().filter_map(Isa::new).collect()
    }

    /// The best level this CPU runs.
    pub fn best() -> Isa {
        let all = Isa::supported();
        // Every architecture has a portable level (Portable or Neon).
        all.last().copied().unwrap_or(Isa(Level::Portable))
    }

    /// The level `ISTNET_ISA` names, or the best this CPU runs where it is
    /// not set: an error for a name no level has, or a level this CPU
    /// does not run.
    pub fn from_env() -> TractResult<Isa> {
        match std::env::var(ISTNET_ISA) {
            Err(_) => Ok(Isa::best()),
            Ok(name) => Isa::named(&name),
        }
    }

    /// The level named `name` (as `ISTNET_ISA` takes it), where this CPU
    /// runs it.
    pub fn named(name: &str) -> TractResult<Isa> {
        let supported = || {
            Isa::supported()
                .iter()
                .map(|isa| isa.level().name())
                .collect::<Vec<_>>()
                .join(", ")
        };
        let Some(level) = Level::from_name(name) else {
            bail!(
                "{ISTNET_ISA}={name}: no such level (this CPU runs: {})",
                supported()
            );
        };
        match Isa::new(level) {
            Some(isa) => Ok(isa),
            None => bail!(
                "{ISTNET_ISA}={name}: this CPU does not run it (it runs: {})",
                supported()
            ),
        }
    }

    pub fn level(self) -> Level {
        self.0
    }

    /// AVX2 and FMA (x86-64 at `avx2` or any level above it).
    pub fn avx2(self) -> bool {
        matches!(
            self.0,
            Level::Avx2 | Level::AvxVnni | Level::Avx512 | Level::Avx512Vnni
        )
    }

    /// At `avxvnni`: AVX-VNNI with AVX2 and FMA, no AVX-512.
    pub fn avx_vnni(self) -> bool {
        self.0 == Level::AvxVnni
    }

    /// AVX-512F, AVX2 and FMA.
    pub fn avx512(self) -> bool {
        matches!(self.0, Level::Avx512 | Level::Avx512Vnni)
    }

    /// AVX-512 VNNI, BW and VL, with AVX-512F, AVX2 and FMA.
    pub fn avx512_vnni(self) -> bool {
        self.0 == Level::Avx512Vnni
    }

    /// AVX-512 VBMI's byte permutes as well as `avx512vnni`, where this
    /// CPU has them (Ice Lake, Zen 4 and later; Cascade Lake has VNNI
    /// without them). Not a level of its own: a kernel that uses them
    /// falls back to what it runs at the levels below.
    pub fn avx512_vbmi(self) -> bool {
        #[cfg(target_arch = "x86_64")]
        return self.avx512_vnni() && std::arch::is_x86_feature_detected!("avx512vbmi");
        #[cfg(not(target_arch = "x86_64"))]
        false
    }

    /// aarch64's NEON (at `neon` or `dotprod`).
    pub fn neon(self) -> bool {
        matches!(self.0, Level::Neon | Level::Dotprod)
    }

    /// The aarch64 dot-product instructions.
    pub fn dotprod(self) -> bool {
        self.0 == Level::Dotprod
    }

    /// x86-64 with AVX2 and no VNNI of either kind (at `avx2` or
    /// `avx512`): int8 products as 16-bit ones (`vpmaddwd`), on the
    /// dot-product panels the crate packs itself, as tract's kernels here
    /// read other ones.
    pub fn widened_int8(self) -> bool {
        matches!(self.0, Level::Avx2 | Level::Avx512)
    }

    /// Whether the kernels run int8 products here where an int8 model
    /// outruns the float one (`ProductK4`: SDOT at `dotprod`, `vpdpbusd`
    /// at `avxvnni` and `avx512vnni`, AVX2's 16-bit products at `avx2`).
    /// At `avx512` the float tiles are twice as wide as the widened int8
    /// ones (which are AVX2's): not counted.
    pub fn int8_products(self) -> bool {
        self.dotprod() || self.avx_vnni() || self.avx512_vnni() || self.0 == Level::Avx2
    }
}

impl fmt::Debug for Isa {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.0.name())
    }
}

impl fmt::Display for Isa {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.0.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_the_best_is_supported() {
        for level in Level::ALL {
            assert_eq!(Level::from_name(level.name()), Some(level));
        }
        assert_eq!(Level::from_name("sse2"), None);
        let supported = Isa::supported();
        assert!(supported.contains(&Isa::best()));
        #[cfg(target_arch = "x86_64")]
        assert_eq!(supported[0].level(), Level::Portable);
        #[cfg(target_arch = "aarch64")]
        assert_eq!(supported[0].level(), Level::Neon);
    }

    #[test]
    fn unknown_and_foreign_levels_are_errors_naming_the_variable() {
        let unknown = Isa::named("sse2").err().map(|e| e.to_string());
        assert!(unknown.is_some_and(|e| e.contains("ISTNET_ISA=sse2")));
        #[cfg(target_arch = "x86_64")]
        let foreign = "neon";
        #[cfg(not(target_arch = "x86_64"))]
        let foreign = "avx2";
        let err = Isa::named(foreign).err().map(|e| e.to_string());
        assert!(err.is_some_and(|e| e.contains("does not run it")));
    }
}
