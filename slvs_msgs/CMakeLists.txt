cmake_minimum_required(VERSION 3.8)
project(slvs_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(builtin_interfaces REQUIRED)
find_package(std_msgs REQUIRED)
find_package(geometry_msgs REQUIRED)
find_package(sensor_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/FringePattern.msg"
  "msg/PatternRequest.msg"
  "msg/FringeFrame.msg"
  "msg/CylinderAxis.msg"
  "msg/SeamCenter.msg"
  "msg/ServoFeatures.msg"
  "msg/ServoStatus.msg"
  "msg/EgmStatus.msg"
  "srv/Capture.srv"
  "srv/TeachFeatures.srv"
  "action/ServoTo.action"
  DEPENDENCIES builtin_interfaces std_msgs geometry_msgs sensor_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
