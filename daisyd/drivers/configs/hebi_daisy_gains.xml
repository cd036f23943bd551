<?xml version="1.0"?>
<!-- Daisy's X-series gains for daisyd (hebi.GroupCommand.read_gains), modules in daisyd/robot.py joint order.
     Control strategy 4: the position and velocity loops give efforts, so position kp is N m / rad, kd and
     velocity kp N m s / rad. A starting point to tune on the robot (HEBI Scope); a stop sets position kp / kd
     to [hebi.stop]'s for its hold, and enable sends this file again. -->
<group_gains>
	<control_strategy>4 4 4 4 4 4 4 4 4 4 4 4 4 4 4 4 4 4</control_strategy>
	<position>
		<kp>30.000000 30.000000 30.000000 30.000000 30.000000 30.000000 30.000000 30.000000 30.000000 30.000000 30.000000 30.000000 30.000000 30.000000 30.000000 30.000000 30.000000 30.000000</kp>
		<ki>0.000000 0.000000 0.000000 0.000000 0.000000 0.000000 0.000000 0.000000 0.000000 0.000000 0.000000 0.000000 0.000000 0.000000 0.000000 0.000000 0.000000 0.000000</ki>
		<kd>1.000000 1.000000 1.000000 1.000000 1.000000 1.000000 1.000000 1.000000 1.000000 1.000000 1.000000 1.000000 1.000000 1.000000 1.000000 1.000000 1.000000 1.000000</kd>
	</position>
	<velocity>
		<kp>5.000000 5.000000 5.000000 5.000000 5.000000 5.000000 5.000000 5.000000 5.000000 5.000000 5.000000 5.000000 5.000000 5.000000 5.000000 5.000000 5.000000 5.000000</kp>
	</velocity>
	<effort />
</group_gains>
