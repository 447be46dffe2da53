//! WGS84 latitude/longitude to the map's local metric frame, as Lanelet2's `UtmProjector(Origin(lat, lon))` does:
//! UTM in the origin's zone (GeographicLib's standard zone rules), minus the origin's UTM coordinates.
//!
//! The transverse Mercator projection uses Krüger's series to sixth order in the third flattening, which is what
//! GeographicLib's `TransverseMercator` evaluates (Karney 2011: errors of a few nanometres within the UTM zone);
//! parity with the lanelet2 package is tested to 1 mm on the real example map.

const A: f64 = 6_378_137.0;
const F: f64 = 1.0 / 298.257_223_563;
const K0: f64 = 0.9996;

/// UTM zone and hemisphere.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Zone {
    pub number: u8,
    pub north: bool,
}

/// GeographicLib's `UTMUPS::StandardZone` for the UTM range (Norway and Svalbard exceptions included).
pub fn standard_zone(lat: f64, lon: f64) -> Zone {
    let mut lon = lon;
    if lon >= 180.0 {
        lon -= 360.0;
    }
    let ilon = (lon.floor() as i64).clamp(-180, 179);
    let mut zone = ((ilon + 186) / 6) as i64;
    let band = ((lat.floor() as i64 + 80) / 8 - 10).clamp(-10, 9);
    if band == 7 && zone == 31 && ilon >= 3 {
        zone = 32;
    } else if band == 9 && (0..42).contains(&ilon) {
        zone = 2 * ((ilon + 183) / 12) + 1;
    }
    Zone {
        number: zone as u8,
        north: lat >= 0.0,
    }
}

fn series() -> (f64, [f64; 6], f64) {
    let n = F / (2.0 - F);
    let (n2, n3) = (n * n, n * n * n);
    let (n4, n5, n6) = (n3 * n, n3 * n2, n3 * n3);
    let big_a = A / (1.0 + n) * (1.0 + n2 / 4.0 + n4 / 64.0 + n6 / 256.0);
    let alpha = [
        n / 2.0 - 2.0 * n2 / 3.0 + 5.0 * n3 / 16.0 + 41.0 * n4 / 180.0 - 127.0 * n5 / 288.0
            + 7891.0 * n6 / 37800.0,
        13.0 * n2 / 48.0 - 3.0 * n3 / 5.0 + 557.0 * n4 / 1440.0 + 281.0 * n5 / 630.0
            - 1_983_433.0 * n6 / 1_935_360.0,
        61.0 * n3 / 240.0 - 103.0 * n4 / 140.0
            + 15061.0 * n5 / 26880.0
            + 167_603.0 * n6 / 181_440.0,
        49561.0 * n4 / 161_280.0 - 179.0 * n5 / 168.0 + 6_601_661.0 * n6 / 7_257_600.0,
        34729.0 * n5 / 80640.0 - 3_418_889.0 * n6 / 1_995_840.0,
        212_378_941.0 * n6 / 319_334_400.0,
    ];
    let e = (F * (2.0 - F)).sqrt();
    (big_a, alpha, e)
}

/// UTM easting and northing (metres, with the 500 km false easting and, south, the 10,000 km false northing) of
/// `(lat, lon)` in degrees, in `zone`.
pub fn utm_forward(lat: f64, lon: f64, zone: Zone) -> (f64, f64) {
    let (big_a, alpha, e) = series();
    let lon0 = f64::from(zone.number) * 6.0 - 183.0;
    let mut dlon = lon - lon0;
    // Longitude difference into [-180, 180).
    dlon = (dlon + 540.0).rem_euclid(360.0) - 180.0;
    let phi = lat.to_radians();
    let lam = dlon.to_radians();
    let s = libm::sin(phi);
    let t = libm::sinh(libm::atanh(s) - e * libm::atanh(e * s));
    let xi_p = libm::atan2(t, libm::cos(lam));
    let eta_p = libm::atanh(libm::sin(lam) / (1.0 + t * t).sqrt());
    let (mut xi, mut eta) = (xi_p, eta_p);
    for (j, a) in alpha.iter().enumerate() {
        let k = 2.0 * (j as f64 + 1.0);
        xi += a * libm::sin(k * xi_p) * libm::cosh(k * eta_p);
        eta += a * libm::cos(k * xi_p) * libm::sinh(k * eta_p);
    }
    let x = 500_000.0 + K0 * big_a * eta;
    let y = K0 * big_a * xi + if zone.north { 0.0 } else { 10_000_000.0 };
    (x, y)
}

/// The local frame of a map: UTM in the origin's zone, shifted so that the origin is (0, 0).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct UtmProjector {
    pub origin_lat: f64,
    pub origin_lon: f64,
    pub zone: Zone,
    offset: (f64, f64),
}

impl UtmProjector {
    pub fn new(origin_lat: f64, origin_lon: f64) -> UtmProjector {
        let zone = standard_zone(origin_lat, origin_lon);
        let offset = utm_forward(origin_lat, origin_lon, zone);
        UtmProjector {
            origin_lat,
            origin_lon,
            zone,
            offset,
        }
    }

    /// Local x, y in metres.
    pub fn forward(&self, lat: f64, lon: f64) -> (f64, f64) {
        let (x, y) = utm_forward(lat, lon, self.zone);
        (x - self.offset.0, y - self.offset.1)
    }

    /// Latitude and longitude of a local point: the inverse of [`UtmProjector::forward`], by fixed-point
    /// iteration on it (the projection is a near-identity up to scale and grid convergence, so each step gains
    /// about two digits; the result reprojects to within a micrometre anywhere within 100 km of the origin).
    pub fn inverse(&self, x: f64, y: f64) -> (f64, f64) {
        const M_PER_DEG_LAT: f64 = 111_132.954;
        const M_PER_DEG_LON_EQ: f64 = 111_319.491;
        let (mut lat, mut lon) = (self.origin_lat, self.origin_lon);
        for _ in 0..12 {
            let (fx, fy) = self.forward(lat, lon);
            lat += (y - fy) / M_PER_DEG_LAT;
            lon += (x - fx) / (M_PER_DEG_LON_EQ * libm::cos(lat.to_radians()));
        }
        (lat, lon)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zones_follow_geographiclib() {
        assert_eq!(
            standard_zone(49.0, 8.4),
            Zone {
                number: 32,
                north: true
            }
        );
        assert_eq!(
            standard_zone(60.0, 4.0),
            Zone {
                number: 32,
                north: true
            }
        ); // Norway exception
        assert_eq!(
            standard_zone(78.0, 10.0),
            Zone {
                number: 33,
                north: true
            }
        ); // Svalbard
        assert_eq!(
            standard_zone(-33.9, 151.2),
            Zone {
                number: 56,
                north: false
            }
        );
        assert_eq!(
            standard_zone(1.288, 103.78),
            Zone {
                number: 48,
                north: true
            }
        );
    }

    #[test]
    fn origin_is_zero_and_east_is_x() {
        let p = UtmProjector::new(49.0, 8.4);
        assert_eq!(p.forward(49.0, 8.4), (0.0, 0.0));
        // 0.001 degrees of longitude at 49 N is about 73 m; y moves by the grid convergence 0.6 deg west of the
        // central meridian.
        let (x, y) = p.forward(49.0, 8.401);
        assert!(x > 72.0 && x < 74.0 && y.abs() < 1.0, "{x} {y}");
    }

    #[test]
    fn inverse_reprojects_within_a_micrometre() {
        let p = UtmProjector::new(49.0, 8.4);
        for (x, y) in [
            (0.0, 0.0),
            (250.0, -40.0),
            (-3000.0, 1200.0),
            (50_000.0, 60_000.0),
        ] {
            let (lat, lon) = p.inverse(x, y);
            let (gx, gy) = p.forward(lat, lon);
            assert!(
                (gx - x).abs() < 1e-6 && (gy - y).abs() < 1e-6,
                "({x}, {y}) -> ({gx}, {gy})"
            );
        }
    }

    #[test]
    fn matches_lanelet2_utm_projector() {
        // From the lanelet2 package (1.2.3):
        //   p = lanelet2.projection.UtmProjector(lanelet2.io.Origin(49, 8.4))
        //   q = p.forward(lanelet2.core.GPSPoint(lat, lon, 0)); (q.x, q.y)
        let p = UtmProjector::new(49.0, 8.4);
        for (lat, lon, x, y) in [
            (
                49.00345654351,
                8.42427590707,
                1778.502345819783,
                370.4953713566065,
            ),
            (49.01, 8.39, -722.4865142742638, 1117.4738252870739),
            (48.9, 8.6, 14569.899784130102, -11212.738245786168),
        ] {
            let (gx, gy) = p.forward(lat, lon);
            assert!(
                (gx - x).abs() < 1e-6 && (gy - y).abs() < 1e-6,
                "({lat}, {lon}): ({gx}, {gy}) vs ({x}, {y})"
            );
        }
    }
}
