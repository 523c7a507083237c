"""Start reloc_node with the installed parameters file.

    ros2 launch nr_reloc reloc.launch.py map_dir:=/path/to/map
    ros2 launch nr_reloc reloc.launch.py map_dir:=/path/to/map namespace:=front autostart:=false \
        color_topic:=/front/color/image_raw depth_topic:=/front/aligned_depth/image_raw \
        camera_info_topic:=/front/color/camera_info use_sim_time:=true

Arguments: map_dir, params_file (default: the installed config/reloc_node.yaml), namespace,
use_sim_time, autostart (false: the node waits unconfigured for `ros2 lifecycle set` or a nav2
lifecycle_manager), and the three camera topics the node's inputs are remapped to.
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.descriptions import ParameterValue
from launch_ros.substitutions import FindPackageShare

ARGUMENTS = [
    ("map_dir", "", "Map directory built by nr-reloc (required)."),
    ("params_file", PathJoinSubstitution([FindPackageShare("nr_reloc"), "config", "reloc_node.yaml"]),
     "Parameters file of the node (its `/**:` section applies under any name and namespace)."),
    ("namespace", "", "Namespace of the node (its topics and services move with it)."),
    ("use_sim_time", "false", "Follow /clock (e.g. a replayed bag's)."),
    ("autostart", "true", "Configure and activate at start-up; false waits for lifecycle transitions."),
    ("color_topic", "/camera/color/image_raw", "Colour image topic (sensor_msgs/Image)."),
    ("depth_topic", "/camera/depth/image_raw", "Depth image registered to colour (sensor_msgs/Image)."),
    ("camera_info_topic", "/camera/color/camera_info", "Colour camera_info topic (sensor_msgs/CameraInfo)."),
]


def generate_launch_description() -> LaunchDescription:
    arg = LaunchConfiguration
    node = Node(
        package="nr_reloc",
        executable="reloc_node",
        name="reloc_node",
        namespace=arg("namespace"),
        output="screen",
        emulate_tty=True,
        parameters=[
            arg("params_file"),
            {
                "map_dir": arg("map_dir"),
                "use_sim_time": ParameterValue(arg("use_sim_time"), value_type=bool),
                "autostart": ParameterValue(arg("autostart"), value_type=bool),
            },
        ],
        remappings=[
            ("color/image", arg("color_topic")),
            ("depth/image", arg("depth_topic")),
            ("color/camera_info", arg("camera_info_topic")),
        ],
    )
    return LaunchDescription(
        [DeclareLaunchArgument(name, default_value=default, description=text) for name, default, text in ARGUMENTS]
        + [node]
    )
