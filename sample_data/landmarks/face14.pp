<!DOCTYPE PickedPoints>
<PickedPoints>
 <DocumentData>
  <DataFileName name=""/>
 </DocumentData>
 <point x="37.125806" y="-152.668717" z="74.154953" active="1" name="chin"/>
 <point x="12.322625" y="-106.841477" z="69.471259" active="1" name="mouth_left"/>
 <point x="62.593919" y="-107.633616" z="74.653466" active="1" name="mouth_right"/>
 <point x="35.137991" y="-74.382859" z="88.267846" active="1" name="nose_tip"/>
 <point x="0.506114" y="-40.524159" z="36.138472" active="1" name="left_eye_left"/>
 <point x="24.658686" y="-41.967970" z="52.536278" active="1" name="left_eye_right"/>
 <point x="37.886555" y="-36.441691" z="63.864934" active="1" name="nose_bridge"/>
 <point x="54.338972" y="-43.732161" z="56.799481" active="1" name="right_eye_left"/>
 <point x="81.657518" y="-42.849549" z="46.099055" active="1" name="right_eye_right"/>
</PickedPoints>
