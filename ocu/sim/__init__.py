"""The software-in-the-loop simulator: world, camera, drone, deck and radio."""
