"""Install script (ament_python): package, shipped config/models as data files, executables."""

import os
from glob import glob

from setuptools import find_packages, setup

package_name = "biview_touch_ros"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*"]),
    # the browser view's page ships inside the package (found next to ros/view_server.py, editable installs too)
    package_data={package_name: ["ros/view_assets/*"]},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{package_name}"]),
        (f"share/{package_name}", ["package.xml"]),
        (f"share/{package_name}/config", sorted(f for f in glob("config/*") if os.path.isfile(f))),
        (f"share/{package_name}/config/layouts", sorted(glob("config/layouts/*.*"))),
        (f"share/{package_name}/config/foxglove", sorted(glob("config/foxglove/*.json"))),
        (f"share/{package_name}/launch", sorted(glob("launch/*.launch.py"))),
        (f"share/{package_name}/models", sorted(glob("models/*.*"))),
        (f"share/{package_name}/models/report", sorted(glob("models/report/*.*"))),
    ],
    install_requires=["setuptools", "numpy", "pyyaml", "openvino"],
    zip_safe=True,
    maintainer="BiView-Touch maintainers",
    maintainer_email="maintainers@biview-touch.invalid",
    description="BiView-Touch bimanual tactile representations for ROS 2 Jazzy",
    license="Apache-2.0",
    classifiers=["License :: OSI Approved :: Apache Software License"],
    tests_require=["pytest"],
    python_requires=">=3.10",
    entry_points={
        "console_scripts": [
            "biview-touch = biview_touch_ros.cli:main",
            "inference_node = biview_touch_ros.commands.node:main",
            "glove_sim_node = biview_touch_ros.commands.sim_glove:main",
            "bag_player = biview_touch_ros.commands.play:main",
            "view_node = biview_touch_ros.commands.view:main",
        ],
    },
)
