"""Plants: the MuJoCo UR5 arm with its Cartesian inner loop, its scene, and the laser tracker."""
