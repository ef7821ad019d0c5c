from glob import glob

from setuptools import find_packages, setup

package_name = "snn_mh_launch"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/launch", glob("launch/*.launch.py")),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="MH-SNN maintainers",
    maintainer_email="maintainers@example.org",
    description=(
        "The front door: train, evaluate and deploy graphs started and watched as processes "
        "(what make train / evaluate / deploy run), and the launch files of the same graphs."
    ),
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "train = snn_mh_launch.train:main",
            "evaluate = snn_mh_launch.evaluate:main",
            "deploy = snn_mh_launch.deploy:main",
            "docker_train = snn_mh_launch.docker_train:main",
        ],
    },
)
