//! Lanelet2 HD maps: OSM ingestion, projection, lanelets and their geometry, the routing graph, map segments,
//! raster layers, and the compiled, memory-mappable map pack.

pub mod dump;
pub mod geometry;
pub mod lanelet;
pub mod osm;
pub mod projection;
pub mod routing;
pub mod rules;
pub mod xml;

pub use osm::MapError;
