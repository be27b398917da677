//! The binarized convolution units of every family the paper compares, and the trait that lets
//! the module shapes and residual blocks be generic over them.
pub mod basic;
pub mod bbcu_shapes;
pub mod bdc;
pub mod bimatting;

pub use basic::{BasicUnit, BasicUnitConfig, BbcuUnit};
pub use bdc::{BdcConfig, BdcUnit, BdcVariant, KernelPlan};
pub use bimatting::{BiMattingConfig, BiMattingUnit};

use crate::error::Result;
use burn::tensor::{Device, Tensor};

/// A module that maps one NCHW tensor to another.
pub trait Forward {
    fn forward(&self, x: Tensor<4>) -> Tensor<4>;
}

/// A family's recipe for one unit `ci → co` at a stride. The module shapes (`shapes`) and the
/// residual blocks (`blocks`) are written once against this trait.
pub trait UnitConfig: Clone {
    type Unit: Forward + burn::module::Module;
    fn unit(&self, ci: usize, co: usize, stride: usize, device: &Device) -> Result<Self::Unit>;
}

/// Shared shape check: stride 1 or 2, and a residual path our units can form.
pub(crate) fn check_unit_shape(family: &str, ci: usize, co: usize, stride: usize, halving: bool) -> Result<()> {
    use crate::error::NnError;
    if ci == 0 || co == 0 {
        return Err(NnError::Config(format!("{family} unit needs non-zero channels, got {ci} -> {co}")));
    }
    if stride != 1 && stride != 2 {
        return Err(NnError::Config(format!("{family} unit stride must be 1 or 2, got {stride}")));
    }
    let ok = co == ci || co == 2 * ci || (halving && 2 * co == ci);
    if !ok {
        let allowed = if halving { "out = in, 2·in or in/2" } else { "out = in or 2·in" };
        return Err(NnError::Config(format!("{family} unit {ci} -> {co}: the residual path needs {allowed}")));
    }
    Ok(())
}

/// Grouped convs need both channel counts divisible by the groups.
pub(crate) fn check_groups(family: &str, ci: usize, co: usize, groups: usize) -> Result<()> {
    if groups == 0 || !ci.is_multiple_of(groups) || !co.is_multiple_of(groups) {
        return Err(crate::error::NnError::Config(format!(
            "{family} unit {ci} -> {co}: groups = {groups} must divide both channel counts"
        )));
    }
    Ok(())
}
