# Error of `mcl-dlf register --json` on a KITTI 00 pair against the ground truth (inv(P_target)·P_source in LiDAR
# frames, via calib.txt). usage: register ... --json | python scripts/kitti_pair_error.py SRC TGT TURN_DEG [KITTI_ROOT]
# (TURN_DEG: the source file was turned by this yaw about z; python with numpy: target/pyvenv/bin/python)
import sys, json, numpy as np
K=sys.argv[4] if len(sys.argv) > 4 else '../shared/data/real/kitti'
src, tgt, turn = int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3])
P=[np.vstack([np.array(l.split(),float).reshape(3,4),[0,0,0,1]]) for l in open(K+'/poses/00.txt')]
tr=None
for l in open(K+'/sequences/00/calib.txt'):
    if l.startswith('Tr:'): tr=np.vstack([np.array(l.split()[1:],float).reshape(3,4),[0,0,0,1]])
T_gt=np.linalg.inv(tr)@np.linalg.inv(P[tgt])@P[src]@tr
c,s=np.cos(np.radians(turn)),np.sin(np.radians(turn))
Rz=np.eye(4); Rz[:2,:2]=[[c,-s],[s,c]]
T_gt=T_gt@np.linalg.inv(Rz)  # source turned by Rz: T_target_turned = T_gt * Rz^-1
for line in sys.stdin:
    if not line.startswith('{'): continue
    j=json.loads(line); T=np.array(j['transform']).reshape(4,4)
    E=np.linalg.inv(T_gt)@T
    ang=np.degrees(np.arccos(np.clip((np.trace(E[:3,:3])-1)/2,-1,1)))
    t=j['timings']
    print(f"err {np.linalg.norm(E[:3,3]):.3f} m {ang:.2f} deg | feat {j['features']['source']}/{j['features']['target']} corr {j['correspondences']} inl {j['inliers']} | total {t['total_ms']:.0f} ms (feat {t['features_ms']:.0f} match {t['matching_ms']:.0f} ransac {t['ransac_ms']:.0f})")
