"""The ``lidar`` service: Velodyne VLP-16 UDP packets in, ``scan`` out."""
