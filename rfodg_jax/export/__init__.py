"""Writing a dataset out in other formats: the paper's CSV, ROS 2 bags, KML tracks."""
