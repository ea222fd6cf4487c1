# One reading of the dose-rate sensor (DBC frame DoseRate) and where the base was when it
# arrived. header.stamp: reception time; header.frame_id: the frame of position (odom).
uint8 RANGE_LOW=0
uint8 RANGE_MEDIUM=1
uint8 RANGE_HIGH=2
uint8 STATUS_OK=0
uint8 STATUS_OVERRANGE=1
uint8 STATUS_WARMING_UP=2
uint8 STATUS_FAULT=3
Header header
float64 dose_rate_usv_h
uint8 range
uint8 status
float64 integration_time_s
geometry_msgs/Point position
