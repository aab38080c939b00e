<!DOCTYPE PickedPoints>
<PickedPoints>
 <DocumentData>
  <DataFileName name=""/>
 </DocumentData>
 <point x="-13.817544" y="-114.697934" z="11.529693" active="1" name="chin"/>
 <point x="-41.359100" y="-74.999742" z="23.091388" active="1" name="mouth_left"/>
 <point x="8.809906" y="-75.731368" z="32.924306" active="1" name="mouth_right"/>
 <point x="-20.517522" y="-48.736702" z="59.209151" active="1" name="nose_tip"/>
 <point x="-61.935327" y="0.959812" z="14.235762" active="1" name="left_eye_left"/>
 <point x="-36.241157" y="-5.337667" z="35.990732" active="1" name="left_eye_right"/>
 <point x="-18.152585" y="-5.443977" z="48.776904" active="1" name="nose_bridge"/>
 <point x="0.456666" y="-7.115942" z="42.840845" active="1" name="right_eye_left"/>
 <point x="33.953613" y="-0.501049" z="30.441243" active="1" name="right_eye_right"/>
</PickedPoints>
