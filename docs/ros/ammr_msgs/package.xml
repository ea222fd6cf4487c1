<?xml version="1.0"?>
<package format="2">
  <name>ammr_msgs</name>
  <version>0.1.0</version>
  <description>Messages of the ammr-hil bridge: DoseRate (one dose-rate reading with its detector range,
    status, counting time and the odometry position where it was taken). msg/DoseRate.msg is
    ammr.bridge.ros_interface.DOSE_RATE_MSG (tests/test_ros_interface.py keeps them equal).</description>
  <maintainer email="ammr-hil@example.invalid">ammr-hil</maintainer>
  <license>MIT</license>
  <buildtool_depend>catkin</buildtool_depend>
  <build_depend>message_generation</build_depend>
  <depend>std_msgs</depend>
  <depend>geometry_msgs</depend>
  <exec_depend>message_runtime</exec_depend>
</package>
