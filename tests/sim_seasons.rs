//! Seasons and per-drive changes: the same places in two months differ in foliage, snow and parked objects while
//! buildings stay; scans rendered in memory at arbitrary poses (the training engineer's path) are deterministic.

use mcl_dlf::geometry::pose_from_xyz_rpy;
use mcl_dlf::sim::{Conditions, Lidar, ObjectClass, SensorKind, World, WorldPreset};

fn counts(world: &World, cond: &Conditions) -> (usize, usize, usize, usize) {
    let lidar = Lidar::new(SensorKind::Hdl32e { azimuth_steps: 720 });
    let scene = world.scene(cond);
    let (mut foliage, mut parked, mut building, mut ground) = (0, 0, 0, 0);
    for (i, n) in world.nodes.iter().enumerate() {
        let [x, y] = n.xy;
        let z = world.ground.height(x as f32, y as f32) as f64 + 1.25;
        let pose = pose_from_xyz_rpy(x, y, z, 0.0, 0.0, 0.0);
        for (class, _) in lidar.classify(&scene, &pose, i as u64) {
            match class {
                Some(ObjectClass::Crown) => foliage += 1,
                Some(ObjectClass::Car | ObjectClass::Pedestrian | ObjectClass::Bicycle) => {
                    parked += 1
                }
                Some(ObjectClass::Building | ObjectClass::Hall) => building += 1,
                None => ground += 1,
                _ => {}
            }
        }
    }
    (foliage, parked, building, ground)
}

#[test]
fn months_differ_in_foliage_and_parked_objects_buildings_stay() {
    let world = World::generate(WorldPreset::Tiny, 21);
    let winter = Conditions {
        variant: 1,
        ..Conditions::for_month(1)
    };
    let summer = Conditions {
        variant: 2,
        ..Conditions::for_month(7)
    };
    let (sw, ss) = (world.scene(&winter), world.scene(&summer));
    // identical static geometry
    let stat = |s: &mcl_dlf::sim::Scene| {
        s.primitives()
            .iter()
            .filter(|p| p.class == ObjectClass::Building || p.class == ObjectClass::Hall)
            .copied()
            .collect::<Vec<_>>()
    };
    assert_eq!(stat(&sw), stat(&ss));
    assert!(!stat(&sw).is_empty());
    // different parked objects
    let parked = |s: &mcl_dlf::sim::Scene| {
        s.primitives()
            .iter()
            .filter(|p| p.class == ObjectClass::Car || p.class == ObjectClass::Pedestrian)
            .copied()
            .collect::<Vec<_>>()
    };
    assert_ne!(parked(&sw), parked(&ss));
    // snow piles only in winter
    let piles = |s: &mcl_dlf::sim::Scene| {
        s.primitives()
            .iter()
            .filter(|p| p.class == ObjectClass::SnowPile)
            .count()
    };
    assert!(piles(&sw) > 0);
    assert_eq!(piles(&ss), 0);

    let (fw, pw, bw, _) = counts(&world, &winter);
    let (fs, ps, bs, _) = counts(&world, &summer);
    assert!(
        fs > 4 * fw.max(1),
        "foliage returns winter {fw}, summer {fs}"
    );
    assert_ne!(pw, ps, "parked-object returns equal: {pw}");
    let rel = (bw as f64 - bs as f64).abs() / bw.max(bs) as f64;
    assert!(rel < 0.25, "building returns winter {bw}, summer {bs}");
    // the same conditions render the same scan twice
    let lidar = Lidar::new(SensorKind::HDL32E);
    let p = pose_from_xyz_rpy(
        world.nodes[1].xy[0],
        world.nodes[1].xy[1],
        2.0,
        0.0,
        0.0,
        1.0,
    );
    assert_eq!(
        lidar.scan(&sw, &p, 3),
        lidar.scan(&world.scene(&winter), &p, 3)
    );
    assert_ne!(lidar.scan(&sw, &p, 3), lidar.scan(&ss, &p, 3));
}

#[test]
fn construction_appears_between_months() {
    let world = World::generate(WorldPreset::Tiny, 21);
    let feb = world.scene(&Conditions::for_month(2));
    let aug = world.scene(&Conditions::for_month(8));
    let cons = |s: &mcl_dlf::sim::Scene| {
        s.primitives()
            .iter()
            .filter(|p| p.class == ObjectClass::Construction)
            .copied()
            .collect::<Vec<_>>()
    };
    assert_ne!(cons(&feb), cons(&aug));
    assert!(!cons(&feb).is_empty() && !cons(&aug).is_empty());
}
