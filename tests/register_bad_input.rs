//! Degenerate input to every registration entry point gives a specific error, never a panic: fewer than 3 points,
//! collinear points, NaN coordinates and NaN features, unmatched dimensions; identical clouds give the identity.

use mcl_dlf::cloud::PointCloud;
use mcl_dlf::register::fpfh::{FpfhParams, compute_fpfh};
use mcl_dlf::register::icp::{IcpParams, IcpTarget, point_to_plane};
use mcl_dlf::register::matching::MatchParams;
use mcl_dlf::register::ransac::RansacParams;
use mcl_dlf::register::{
    FailureReason, Features, Method, PipelineConfig, RegistrationError, register_clouds,
    register_features,
};
use nalgebra::{Isometry3, Point3, Vector3};

fn line(n: usize) -> PointCloud {
    PointCloud::from_points(
        (0..n)
            .map(|i| Point3::new(i as f32 * 0.1, 0.05 * i as f32, 1.0))
            .collect(),
    )
}

/// A box-shaped room (4 walls, floor, ceiling) sampled every 0.2 m.
fn room() -> PointCloud {
    let mut p = Vec::new();
    for i in 0..50 {
        for j in 0..15 {
            let (a, b) = (i as f32 * 0.2 - 5.0, j as f32 * 0.2);
            p.push(Point3::new(a, -3.0, b));
            p.push(Point3::new(a, 4.0, b));
            p.push(Point3::new(-5.0, a * 0.7, b));
            p.push(Point3::new(5.0, a * 0.7, b));
        }
        for j in 0..35 {
            p.push(Point3::new(i as f32 * 0.2 - 5.0, j as f32 * 0.2 - 3.0, 0.0));
        }
    }
    PointCloud::from_points(p)
}

#[test]
fn too_few_points_for_every_method() {
    let two = PointCloud::from_points(vec![Point3::origin(), Point3::new(1.0, 0.0, 0.0)]);
    let ok = room();
    for m in [Method::Icp, Method::Fpfh, Method::FpfhIcp] {
        for (s, t) in [(&two, &ok), (&ok, &two)] {
            let r = register_clouds(
                s,
                t,
                m,
                Some(&Isometry3::identity()),
                &PipelineConfig::default(),
            );
            assert!(
                matches!(r, Err(RegistrationError::TooFewPoints { .. })),
                "{m}: {r:?}"
            );
        }
    }
}

#[test]
fn collinear_clouds_are_degenerate() {
    let l = line(200);
    for m in [Method::Icp, Method::Fpfh, Method::FpfhIcp] {
        let r = register_clouds(
            &l,
            &l,
            m,
            Some(&Isometry3::identity()),
            &PipelineConfig::for_voxel(0.05),
        );
        assert!(
            matches!(r, Err(RegistrationError::Failed { .. })),
            "{m}: {r:?}"
        );
    }
    let normals = vec![Vector3::z(); 200];
    assert!(matches!(
        point_to_plane(
            &l.points,
            &IcpTarget::with_normals(&l.points, &normals).expect("target"),
            &Isometry3::identity(),
            &IcpParams::default()
        ),
        Err(RegistrationError::Failed {
            reason: FailureReason::SingularSystem
        })
    ));
}

#[test]
fn nan_points_and_features_are_rejected() {
    let mut c = room();
    c.points[10].x = f32::NAN;
    let normals = vec![Vector3::z(); c.len()];
    assert!(matches!(
        compute_fpfh(&c.points, &normals, &FpfhParams::for_voxel(0.2)),
        Err(RegistrationError::NonFinitePoint { .. })
    ));
    assert!(matches!(
        IcpTarget::with_normals(&c.points, &normals),
        Err(RegistrationError::NonFinitePoint { .. })
    ));
    let pts = vec![
        Point3::new(0.0f32, 0.0, 0.0),
        Point3::new(1.0, 0.0, 0.0),
        Point3::new(0.0, 1.0, 0.0),
    ];
    let mut data = vec![0.5f32; 3 * 192];
    data[192 + 7] = f32::NAN;
    assert!(matches!(
        Features::new("query", pts.clone(), data, 192),
        Err(RegistrationError::NonFiniteFeature { row: 1, .. })
    ));
    let a = Features::new("a", pts.clone(), vec![0.5; 3 * 192], 192).expect("features");
    let b = Features::new("b", pts, vec![0.5; 3 * 48], 48).expect("features");
    assert!(matches!(
        register_features(
            &a,
            &b,
            &MatchParams::default(),
            &RansacParams::default(),
            None
        ),
        Err(RegistrationError::DimensionMismatch { .. })
    ));
}

#[test]
fn identical_clouds_register_to_identity_with_caller_features() {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/data/samples/kitti/sequences/00/velodyne/000094.bin"
    );
    let c = mcl_dlf::cloud::read_cloud(std::path::Path::new(path), None)
        .expect("reads")
        .cloud;
    let cfg = PipelineConfig::for_voxel(0.4);
    let f = mcl_dlf::register::pipeline::fpfh_features(&c, &cfg).expect("features");
    let r = register_features(
        &f,
        &f,
        &MatchParams::default(),
        &RansacParams::with_threshold(0.3),
        None,
    )
    .expect("registers");
    assert!(
        r.transform.translation.vector.norm() < 1e-4 && r.transform.rotation.angle() < 1e-5,
        "{:?}",
        r.transform
    );
    assert!(r.fitness > 0.9, "fitness {}", r.fitness);
    let r = register_clouds(
        &room(),
        &room(),
        Method::FpfhIcp,
        None,
        &PipelineConfig::for_voxel(0.2),
    );
    assert!(r.is_ok(), "{r:?}");
}
