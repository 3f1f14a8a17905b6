"""mcl-dlf Python client package: the wire protocol mirror (`proto`) and the iceoryx2 IPC client (`client`)."""
