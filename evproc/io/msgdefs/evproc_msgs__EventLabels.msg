# Per-event ground truth of one events message (same stamp): obstacle id, 0 static scene, 65535 noise.
std_msgs/Header header
uint16[] labels
