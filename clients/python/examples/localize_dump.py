"""Example: localize one robot over IPC from Python.

    mcl-dlf serve --map MAP &
    mcl-dlf-replay --dataset WORLD --session 2025-02-04 --robot r1 --max-scans 60 --dump --out /tmp/drive
    PYTHONPATH=clients/python python clients/python/examples/localize_dump.py /tmp/drive py1
"""

import sys

from mcl_dlf.replay import last_fix_error, replay


def main():
    folder, robot = sys.argv[1], (sys.argv[2] if len(sys.argv) > 2 else "py1")
    client, poses, scans = replay(folder, robot)
    status, err = last_fix_error(poses, scans)
    print(f"{robot}: {len(poses)} poses, last fix {status}, error {err:.2f} m" if err is not None else "no fix")
    print(client.status())


if __name__ == "__main__":
    main()
