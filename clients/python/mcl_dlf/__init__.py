"""mcl-dlf Python client package: the wire protocol mirror (`proto`); the IPC client comes in a later issue."""
