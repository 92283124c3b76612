"""Pure core of the ``lidar`` service: datagrams in, sweeps out (no sockets, no bus)."""
