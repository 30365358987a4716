"""den3d-ros: den3d on a robot's ROS topics.

* :mod:`den3d_ros.bridge`: the ROS 1 node (``den3d-ros-bridge``): ``sensor_msgs/PointCloud2``
  clouds and ``sensor_msgs/Image`` view triplets in, den3d's answers out as JSON, asking its
  teacher when den3d does not know the object and teaching through a label topic.
* :mod:`den3d_ros.pointcloud2` and :mod:`den3d_ros.image`: PointCloud2 and Image decoding with
  numpy alone (no ROS import), so ROS 2 nodes use them as they are.

Only the decoding modules are imported here; the node imports rospy when it starts.
"""

__version__ = "0.1.0"
