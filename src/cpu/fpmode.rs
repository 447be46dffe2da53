//! Subnormal floats flushed to zero while the engine runs.
//!
//! Trained weights make some intermediates subnormal (magnitudes below 1.2e-38); x86 and many Arm cores handle
//! those in microcode, tens of times slower than normal numbers. Measured: the demo model's forward pass on its
//! scene took 48 ms (p50) with subnormals and about 16 ms with them flushed; the PyTorch trainer saw the same
//! effect (2.7x). [`FlushSubnormals`] sets flush-to-zero and denormals-are-zero (x86_64: MXCSR FTZ | DAZ;
//! aarch64: FPCR.FZ) for the current thread and restores the caller's mode when dropped, so the vehicle software's
//! own floating-point environment is left as it was.
//!
//! Effect on results: values below 1.2e-38 become 0. Against the 1e-4 parity tolerance that is nothing, and the
//! outputs stay bit-identical from run to run (the mode is the same every call). Rust and LLVM assume the default
//! floating-point environment when folding constants at compile time; no constant the engine folds is subnormal,
//! so compile-time and run-time arithmetic agree.
//!
//! Under Miri (which cannot run inline assembly and does not model MXCSR or FPCR) the guard does nothing, so that
//! the row-split helper, which holds one for its whole life, can be interpreted (tests/split_small.rs).

/// The caller's floating-point mode, restored on drop (see the module docs).
pub struct FlushSubnormals {
    #[cfg(all(any(target_arch = "x86_64", target_arch = "aarch64"), not(miri)))]
    saved: u64,
}

impl FlushSubnormals {
    /// Flushes subnormals on this thread until the guard is dropped.
    #[allow(unsafe_code)]
    #[allow(clippy::new_without_default)]
    pub fn new() -> FlushSubnormals {
        #[cfg(all(target_arch = "x86_64", not(miri)))]
        {
            let mut csr: u32 = 0;
            // SAFETY: stmxcsr stores the 32-bit MXCSR register into the local; ldmxcsr loads a value that differs
            // only in the FTZ (bit 15) and DAZ (bit 6) control bits, which every x86_64 CPU implements (SSE2).
            unsafe {
                core::arch::asm!("stmxcsr [{}]", in(reg) &mut csr, options(nostack, preserves_flags));
                let new = csr | (1 << 15) | (1 << 6);
                core::arch::asm!("ldmxcsr [{}]", in(reg) &new, options(nostack, preserves_flags, readonly));
            }
            FlushSubnormals {
                saved: u64::from(csr),
            }
        }
        #[cfg(all(target_arch = "aarch64", not(miri)))]
        {
            let fpcr: u64;
            // SAFETY: reads FPCR and writes it back with the FZ bit (24) set; FPCR is per thread and FZ is
            // architectural on every AArch64 core.
            unsafe {
                core::arch::asm!("mrs {}, fpcr", out(reg) fpcr, options(nomem, nostack, preserves_flags));
                core::arch::asm!("msr fpcr, {}", in(reg) fpcr | (1 << 24), options(nomem, nostack, preserves_flags));
            }
            FlushSubnormals { saved: fpcr }
        }
        #[cfg(any(not(any(target_arch = "x86_64", target_arch = "aarch64")), miri))]
        {
            FlushSubnormals {}
        }
    }
}

impl Drop for FlushSubnormals {
    #[allow(unsafe_code)]
    fn drop(&mut self) {
        #[cfg(all(target_arch = "x86_64", not(miri)))]
        {
            let csr = self.saved as u32;
            // SAFETY: restores the MXCSR value read in `new`.
            unsafe {
                core::arch::asm!("ldmxcsr [{}]", in(reg) &csr, options(nostack, preserves_flags, readonly))
            };
        }
        #[cfg(all(target_arch = "aarch64", not(miri)))]
        {
            // SAFETY: restores the FPCR value read in `new`.
            unsafe {
                core::arch::asm!("msr fpcr, {}", in(reg) self.saved, options(nomem, nostack, preserves_flags))
            };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn subnormals_flush_inside_the_guard_only() {
        let tiny = std::hint::black_box(1e-30f32);
        let scale = std::hint::black_box(1e-10f32);
        assert!((tiny * scale) > 0.0, "subnormal result without the guard");
        {
            let _g = FlushSubnormals::new();
            let r = std::hint::black_box(tiny) * std::hint::black_box(scale);
            if cfg!(all(
                any(target_arch = "x86_64", target_arch = "aarch64"),
                not(miri)
            )) {
                assert_eq!(r, 0.0);
            }
        }
        assert!(
            (std::hint::black_box(tiny) * std::hint::black_box(scale)) > 0.0,
            "mode restored"
        );
    }
}
