//! Which SICK device recorded a capture, and what follows from it: the unit of the
//! layer-angle field, the layer numbering, the default minimum range.
//!
//! The device is named by the capture itself when it holds the start-up answers
//! (`sRA DeviceIdent`, `FirmwareVersion`, `SerialNumber`, `LocationName`), by the option
//! `device` of `decode_sick`, or, for the MRS1000 only, recognised from its layer-angle
//! values (250, 0, -250, -500: no other device sends these). A device whose layer unit is
//! not known is refused by name, never decoded into a flattened cloud.

use serde::{Deserialize, Serialize};

/// SICK device families that send `LMDscandata`, as far as bedscan decodes them.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "lowercase")]
pub enum Family {
    /// LMS100, LMS111, LMS151 ... (one plane, 270 deg).
    Lms1xx,
    /// LMS500 series (one plane, up to 5 echoes).
    Lms5xx,
    /// LMS1000 (LMS1104): four measuring modules in one plane.
    Lms1000,
    /// LMS4000 line scanner (one plane).
    Lms4000,
    /// TiM2xx..TiM8xx (one plane).
    Tim,
    /// MRS1000 (MRS1104): four layers at -2.5, 0, +2.5, +5 deg.
    Mrs1000,
    /// MRS6000 (MRS6124): 24 layers.
    Mrs6000,
}

impl Family {
    pub const ALL: [Family; 7] = [
        Family::Lms1xx,
        Family::Lms5xx,
        Family::Lms1000,
        Family::Lms4000,
        Family::Tim,
        Family::Mrs1000,
        Family::Mrs6000,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Family::Lms1xx => "LMS1xx",
            Family::Lms5xx => "LMS5xx",
            Family::Lms1000 => "LMS1000",
            Family::Lms4000 => "LMS4000",
            Family::Tim => "TiM",
            Family::Mrs1000 => "MRS1000",
            Family::Mrs6000 => "MRS6000",
        }
    }

    /// Degrees per unit of the telegram's layer-angle field, `None` for single-plane
    /// devices (whose field must be 0). The LMS1000's four modules scan one plane: their
    /// layer values only number the modules (elevation 0, as sick_scan_xd treats them).
    pub fn layer_unit_deg(self) -> Option<f64> {
        match self {
            Family::Mrs1000 => Some(0.01),
            Family::Mrs6000 => Some(0.005),
            Family::Lms1000 => Some(0.0),
            _ => None,
        }
    }

    /// The default of `decode_sick`'s `min_range_m`: a range below it is an error code
    /// or a reflection inside the housing, not a point (docs/sick-data.md "Error codes
    /// and the minimum range" gives the evidence). 50 mm for every family: a TiM's
    /// blinded-beam code (2 mm) lies far below it, while the bundled recordings show real
    /// surfaces from 62 mm (LMS111) and 95 mm (MRS1104), well below the data sheets'
    /// working ranges; nothing outside a scanner's housing is nearer than 50 mm to its
    /// optical centre.
    pub fn default_min_range_m(self) -> f64 {
        0.05
    }

    /// The family of a `DeviceIdent` (or `DItype`) name, or why the device is refused.
    pub fn from_device_ident(name: &str) -> Result<Option<Family>, String> {
        let n = name.trim().to_ascii_uppercase();
        let refuse = |what: &str| {
            Err(format!(
                "the device names itself {name:?} (its DeviceIdent or DItype answer): {what} is not supported"
            ))
        };
        if let Some(rest) = n.strip_prefix("LMS") {
            let digits: String = rest.chars().take_while(|c| c.is_ascii_digit()).collect();
            return Ok(Some(match rest.chars().next() {
                // LMS1000 family: "LMS1xxx", "LMS1104"; LMS1xx: "LMS1xx", "LMS111", "LMS151".
                Some('1') if rest.starts_with("1XXX") || digits.len() >= 4 => Family::Lms1000,
                Some('1') => Family::Lms1xx,
                Some('5') => Family::Lms5xx,
                Some('4') => Family::Lms4000,
                _ => return refuse("this LMS"),
            }));
        }
        if n.starts_with("TIM2") {
            // sick_scan_xd gives the TiM240 another angle origin than every other TiM.
            return refuse("the TiM2xx (its angle origin differs from the other TiMs)");
        }
        if n.starts_with("TIM") {
            return Ok(Some(Family::Tim));
        }
        if n.starts_with("MRS1") {
            return Ok(Some(Family::Mrs1000));
        }
        if n.starts_with("MRS6") {
            return Ok(Some(Family::Mrs6000));
        }
        for (prefix, what) in [
            (
                "NAV",
                "a NAV navigation scanner (it turns clockwise, angles -180..180)",
            ),
            ("LRS", "an LRS scanner (angles and direction differ)"),
            ("OEM", "an OEM15xx scanner"),
            ("RMS", "an RMS radar"),
            ("MULTISCAN", "the multiScan (compact/MSGPACK data over UDP)"),
            ("PICOSCAN", "the picoScan (compact/MSGPACK data over UDP)"),
            ("LD-", "an LD-MRS / LD-LRS (another protocol)"),
        ] {
            if n.starts_with(prefix) {
                return refuse(what);
            }
        }
        Ok(None)
    }

    /// The 0-based layer number of a telegram with layer-angle field `raw` (ascending
    /// elevation), for families with a fixed set of layers; `None` otherwise.
    pub fn layer_of(self, raw: i16) -> Option<u8> {
        match self {
            // 250, 0, -250, -500 (1/100 deg) = -2.5, 0, +2.5, +5 deg.
            Family::Mrs1000 => match raw {
                250 => Some(0),
                0 => Some(1),
                -250 => Some(2),
                -500 => Some(3),
                _ => None,
            },
            // -2638 + 125 k (1/200 deg) = +13.19 - 0.625 k deg, k = 0..23.
            Family::Mrs6000 => {
                let k = raw as i32 + 2638;
                (k % 125 == 0 && (0..24 * 125).contains(&k)).then(|| (23 - k / 125) as u8)
            }
            _ => None,
        }
    }
}

/// What a capture says about its device (start-up answers and telegram fields).
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct DeviceAnswers {
    /// `sRA DeviceIdent`: device type and its version string.
    pub device_ident: Option<String>,
    pub device_ident_version: Option<String>,
    /// `sRA DItype`: the device type, as other SICK devices (the RMS radars, newer TiM and
    /// LMS firmware) answer it instead of or besides `DeviceIdent`.
    pub device_type: Option<String>,
    /// `sRA FirmwareVersion`.
    pub firmware: Option<String>,
    /// `sRA SerialNumber` (text, as the device answers it).
    pub serial_number: Option<String>,
    /// `sRA LocationName`.
    pub location_name: Option<String>,
}

impl DeviceAnswers {
    /// Takes the strings of one answer telegram (`name` as counted: `sRA DeviceIdent`).
    pub(crate) fn take(&mut self, name: &str, strings: Vec<String>) {
        let mut s = strings.into_iter();
        match name {
            "sRA DeviceIdent" => {
                self.device_ident = s.next();
                self.device_ident_version = s.next();
            }
            "sRA DItype" => self.device_type = s.next(),
            "sRA FirmwareVersion" => self.firmware = s.next(),
            "sRA SerialNumber" => self.serial_number = s.next(),
            "sRA LocationName" => self.location_name = s.next(),
            _ => {}
        }
    }

    /// The device's own name for its type and the answer that gave it: `DeviceIdent`, else
    /// `DItype`.
    pub fn type_name(&self) -> Option<(&'static str, &str)> {
        match (&self.device_ident, &self.device_type) {
            (Some(n), _) => Some(("DeviceIdent", n.as_str())),
            (None, Some(n)) => Some(("DItype", n.as_str())),
            (None, None) => None,
        }
    }

    /// Answer telegrams whose strings [`take`](Self::take) keeps.
    pub(crate) fn wants(name: &str) -> bool {
        matches!(
            name,
            "sRA DeviceIdent"
                | "sRA DItype"
                | "sRA FirmwareVersion"
                | "sRA SerialNumber"
                | "sRA LocationName"
        )
    }
}

/// How each telegram's layer-angle field is read.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Identification {
    /// `None`: not identified (then only single-plane telegrams are decoded).
    pub family: Option<Family>,
    /// How it was identified, in words (for reports).
    pub identified_by: String,
}

impl Identification {
    /// The layer number (0-based, ascending elevation) and elevation in degrees of a
    /// telegram whose layer-angle field is `raw`; `Err` names why it cannot be read.
    /// Without a family only 0 is understood; `distinct` is the set of raw values in the
    /// capture (the LMS1000's modules are numbered by it).
    pub fn layer(&self, raw: i16, distinct: &[i16]) -> Result<(u8, f64), String> {
        let unit = self.family.and_then(Family::layer_unit_deg);
        match (self.family, unit) {
            (Some(f), Some(unit)) => {
                let layer = match f.layer_of(raw) {
                    Some(l) => l,
                    None if f == Family::Lms1000 => {
                        // Numbered by descending raw value, like the MRS1000's.
                        distinct.iter().filter(|&&d| d > raw).count() as u8
                    }
                    None => {
                        return Err(format!(
                            "layer-angle value {raw} is not one of the {} layers ({})",
                            f.name(),
                            match f {
                                Family::Mrs1000 => "250, 0, -250, -500 in 1/100 deg",
                                _ => "-2638 + 125 k in 1/200 deg, k = 0..23",
                            }
                        ))
                    }
                };
                Ok((layer, -(raw as f64) * unit))
            }
            _ if raw == 0 => Ok((0, 0.0)),
            (Some(f), None) => Err(format!(
                "the layer-angle field is {raw}, but a {} scans one plane (its field is 0): the capture does not fit the device it names",
                f.name()
            )),
            (None, _) => Err(format!(
                "the layer-angle field is {raw}: a multi-layer device, whose unit is not known because the device is not identified ({}). bedscan knows the MRS1000 (1/100 deg) and MRS6000 (1/200 deg): set decode_sick's option `device` to the device that recorded it",
                self.identified_by
            )),
        }
    }
}

/// Which device recorded a capture: the option `device` (if given), the capture's
/// `DeviceIdent` answer, or the MRS1000's layer-angle signature; `Err` names a device that
/// is not supported or an option that contradicts the capture.
pub fn identify(
    answers: &DeviceAnswers,
    layer_values: &[i16],
    option: Option<Family>,
) -> Result<Identification, String> {
    let (answer, from_ident) = match answers.type_name() {
        Some((answer, name)) => (
            answer,
            Family::from_device_ident(name)?.map(|f| (f, name.to_string())),
        ),
        None => ("DeviceIdent", None),
    };
    if let Some(f) = option {
        if let Some((g, name)) = &from_ident {
            if *g != f {
                return Err(format!(
                    "option `device: {}` contradicts the capture's {answer} {name:?} ({}); remove the option or fix it",
                    f.name().to_ascii_lowercase(),
                    g.name()
                ));
            }
        }
        return Ok(Identification {
            family: Some(f),
            identified_by: "option `device`".into(),
        });
    }
    if let Some((f, name)) = from_ident {
        return Ok(Identification {
            family: Some(f),
            identified_by: format!("{answer} answer {name:?}"),
        });
    }
    let mrs1000 = [250i16, 0, -250, -500];
    if layer_values.len() > 1 && layer_values.iter().all(|v| mrs1000.contains(v)) {
        return Ok(Identification {
            family: Some(Family::Mrs1000),
            identified_by: "its layer-angle values (250, 0, -250, -500: the MRS1000's four layers)"
                .into(),
        });
    }
    Ok(Identification {
        family: None,
        identified_by: match answers.type_name() {
            Some((answer, name)) => format!("{answer} {name:?} names no family bedscan knows"),
            None => "the capture holds no DeviceIdent or DItype answer".into(),
        },
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_ditype_answer_names_the_device_when_deviceident_is_missing() {
        let mut a = DeviceAnswers::default();
        a.take("sRA DItype", vec!["RMS2731C-636111".into()]);
        let e = identify(&a, &[0], None).unwrap_err();
        assert!(e.contains("RMS2731C") && e.contains("RMS radar"), "{e}");
        a.take("sRA DItype", vec!["TiM871S".into()]);
        let id = identify(&a, &[0], None).unwrap();
        assert_eq!(id.family, Some(Family::Tim));
        assert_eq!(id.identified_by, "DItype answer \"TiM871S\"");
        // DeviceIdent wins over DItype.
        a.take("sRA DeviceIdent", vec!["LMS5xx".into(), "1.0".into()]);
        assert_eq!(
            identify(&a, &[0], None).unwrap().family,
            Some(Family::Lms5xx)
        );
    }

    #[test]
    fn device_ident_names_map_to_families() {
        for (name, family) in [
            ("MRS1xxxx", Family::Mrs1000),
            ("MRS1104C", Family::Mrs1000),
            ("MRS6124", Family::Mrs6000),
            ("LMS1xx", Family::Lms1xx),
            ("LMS111", Family::Lms1xx),
            ("LMS151-10100", Family::Lms1xx),
            ("LMS1104C", Family::Lms1000),
            ("LMS1xxx", Family::Lms1000),
            ("LMS5xx", Family::Lms5xx),
            ("LMS511", Family::Lms5xx),
            ("LMS4000", Family::Lms4000),
            ("TiM781S", Family::Tim),
            ("TiM5xx", Family::Tim),
        ] {
            assert_eq!(Family::from_device_ident(name), Ok(Some(family)), "{name}");
        }
        assert_eq!(Family::from_device_ident("something else"), Ok(None));
        for refused in ["NAV350", "LRS4000", "TiM240", "RMS1000", "picoScan150"] {
            let e = Family::from_device_ident(refused).unwrap_err();
            assert!(e.contains(refused) && e.contains("not supported"), "{e}");
        }
    }

    #[test]
    fn identification_and_layers() {
        let none = DeviceAnswers::default();
        let mrs = DeviceAnswers {
            device_ident: Some("MRS1xxxx".into()),
            ..Default::default()
        };
        let values = [250, -500, 0, -250];
        // Named by the capture, by the option, or by the MRS1000's signature.
        for (answers, option, by) in [
            (&mrs, None, "DeviceIdent"),
            (&none, Some(Family::Mrs1000), "option"),
            (&none, None, "layer-angle values"),
        ] {
            let id = identify(answers, &values, option).unwrap();
            assert_eq!(id.family, Some(Family::Mrs1000));
            assert!(id.identified_by.contains(by), "{}", id.identified_by);
            assert_eq!(id.layer(-500, &values), Ok((3, 5.0)));
            assert!(id.layer(125, &values).unwrap_err().contains("not one of"));
        }
        // An option that contradicts the capture is an error.
        let e = identify(&mrs, &values, Some(Family::Lms1xx)).unwrap_err();
        assert!(e.contains("contradicts") && e.contains("MRS1xxxx"), "{e}");
        // Unknown unit: refused, naming the way out.
        let id = identify(&none, &[0, 100, 200], None).unwrap();
        assert_eq!(id.family, None);
        assert_eq!(id.layer(0, &[0, 100, 200]), Ok((0, 0.0)));
        let e = id.layer(100, &[0, 100, 200]).unwrap_err();
        assert!(e.contains("not identified") && e.contains("device"), "{e}");
        // A single-plane device with a layer angle: the capture does not fit it.
        let lms = identify(&none, &[0, 250], Some(Family::Lms1xx)).unwrap();
        assert!(lms.layer(250, &[0, 250]).unwrap_err().contains("one plane"));
        // The LMS1000's modules: numbered, all at elevation 0.
        let l = identify(&none, &[7, 3], Some(Family::Lms1000)).unwrap();
        assert_eq!(l.layer(7, &[7, 3]), Ok((0, 0.0)));
        assert_eq!(l.layer(3, &[7, 3]).unwrap().0, 1);
    }

    #[test]
    fn layers_are_numbered_by_elevation() {
        let f = Family::Mrs1000;
        let unit = f.layer_unit_deg().unwrap();
        let mut by_layer: Vec<(u8, f64)> = [250i16, 0, -250, -500]
            .iter()
            .map(|&r| (f.layer_of(r).unwrap(), -(r as f64) * unit))
            .collect();
        by_layer.sort_by_key(|l| l.0);
        assert_eq!(by_layer, vec![(0, -2.5), (1, 0.0), (2, 2.5), (3, 5.0)]);
        assert_eq!(f.layer_of(125), None);
        let m = Family::Mrs6000;
        assert_eq!(m.layer_of(-2638), Some(23)); // +13.19 deg, the highest
        assert_eq!(m.layer_of(-2638 + 23 * 125), Some(0));
        assert_eq!(m.layer_of(-2638 + 24 * 125), None);
        assert_eq!(m.layer_of(-2600), None);
        assert!(Family::Lms1xx.layer_unit_deg().is_none());
    }
}
