//! The electrosurgical energy switch (in parallel with the surgeon's pedal).

use serde::{Deserialize, Serialize};

use crate::DeviceError;

/// Which generator output is switched on.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum EnergyMode {
    Monopolar,
    Bipolar,
}

/// A switch that turns one energy mode on at a time.
///
/// `set(None)` (energy off) must always be attempted by callers on shutdown and must succeed
/// whenever the device can be reached, even in fault: off is the safe state.
pub trait EnergySwitch {
    fn name(&self) -> &str;
    /// Turns `mode` on (and any other mode off), or everything off with `None`.
    fn set(&mut self, mode: Option<EnergyMode>) -> Result<(), DeviceError>;
    /// The mode that is on now, as the device reports it.
    fn state(&mut self) -> Result<Option<EnergyMode>, DeviceError>;
    /// Why the switch is in fault (it then keeps energy off and refuses to turn it on).
    fn fault(&mut self) -> Option<String>;
}

/// A boxed switch and a borrowed one are switches too.
macro_rules! forward_energy {
    ($($ptr:ty),*) => {$(
        impl<E: EnergySwitch + ?Sized> EnergySwitch for $ptr {
            fn name(&self) -> &str {
                (**self).name()
            }
            fn set(&mut self, mode: Option<EnergyMode>) -> Result<(), DeviceError> {
                (**self).set(mode)
            }
            fn state(&mut self) -> Result<Option<EnergyMode>, DeviceError> {
                (**self).state()
            }
            fn fault(&mut self) -> Option<String> {
                (**self).fault()
            }
        }
    )*};
}
forward_energy!(Box<E>, &mut E);
