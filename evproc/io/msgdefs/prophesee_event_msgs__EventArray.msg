std_msgs/Header header
uint32 height
uint32 width
prophesee_event_msgs/Event[] events
