"""flexsat_ros: SIL attitude control of an orbiting flexible spacecraft over ROS 2."""
