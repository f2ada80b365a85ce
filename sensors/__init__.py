"""What the instruments report (overhead camera, scanning sonar); never what the filters believe."""
