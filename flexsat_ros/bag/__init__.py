"""rosbag2 bags (MCAP storage) on the mcap library: write (crash-safe), read, recover; and the run a
bag holds (:mod:`flexsat_ros.bag.run`). No rclpy import here: messages are CDR bytes."""
from .errors import BagError, BagExistsError
from .read import BagInfo, BagMessage, BagReader, TopicInfo, bag_info, read_bag
from .recover import recover
from .schema import message_definition, qos_profiles_yaml, type_description_hash
from .write import DEFAULT_CHUNK_SIZE, BagWriter

__all__ = ['BagError', 'BagExistsError', 'BagMessage', 'BagInfo', 'TopicInfo', 'BagWriter', 'BagReader',
           'read_bag', 'bag_info', 'recover', 'message_definition', 'type_description_hash',
           'qos_profiles_yaml', 'DEFAULT_CHUNK_SIZE']
